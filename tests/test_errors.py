"""napas_gpt.errors: one-line user errors, exit code 2 in scripts, the number validators."""

from __future__ import annotations

import math

import pytest

from napas_gpt.errors import (
    NapasError,
    exit_on_user_error,
    finite_number,
    nonnegative_number,
    positive_number,
    six_numbers,
)


def test_a_user_error_is_one_line_and_exits_2(capsys):
    @exit_on_user_error
    def main() -> None:
        raise NapasError("data.path: file\n  not found")

    with pytest.raises(SystemExit) as done:
        main()
    assert done.value.code == 2
    assert capsys.readouterr().err == "error: data.path: file not found\n"


def test_other_exceptions_are_not_swallowed():
    @exit_on_user_error
    def main() -> None:
        raise KeyError("a bug, not bad input")

    with pytest.raises(KeyError):
        main()


@pytest.mark.parametrize(
    "check, value, message",
    [
        (finite_number, "abc", "rate must be a number, got 'abc'"),
        (finite_number, math.nan, "rate must be finite"),
        (positive_number, 0.0, "rate must be positive and finite"),
        (positive_number, None, "rate must be a positive number, got None"),
        (nonnegative_number, -1.0, "rate must be >= 0 and finite"),
    ],
)
def test_number_validators_name_what_and_where(check, value, message):
    with pytest.raises(NapasError, match="^sim.rate: " + message.replace("(", "\\(")):
        check(value, "rate", "sim.rate")
    assert check("2.5", "rate", "sim.rate") == 2.5


def test_six_numbers_checks_the_count_and_each_value():
    assert six_numbers([0, 1, 2, 3, 4, "5"], "std", "twin.sensors") == (0, 1, 2, 3, 4, 5)
    with pytest.raises(NapasError, match=r"^twin.sensors: std must be a list of 6 numbers"):
        six_numbers([1.0, 2.0], "std", "twin.sensors")
    with pytest.raises(NapasError, match=r"^twin.sensors: std must be a list of 6 numbers"):
        six_numbers(3.0, "std", "twin.sensors")
    with pytest.raises(NapasError, match=r"^twin.sensors: std\[2\] must be >= 0"):
        six_numbers([0, 0, -1, 0, 0, 0], "std", "twin.sensors")
    with pytest.raises(NapasError, match=r"^m: masses\[0\] must be positive"):
        six_numbers([0] * 6, "masses", "m", positive_number)


def test_whole_number_for_seeds_and_counts():
    from napas_gpt.errors import whole_number

    assert whole_number(3, "seed", "sim") == 3 and whole_number("4", "seed", "sim") == 4
    for bad in (-1, 1.5, "abc", None, math.inf):
        with pytest.raises(NapasError, match=r"^sim: seed must be a whole number >= 0"):
            whole_number(bad, "seed", "sim")
