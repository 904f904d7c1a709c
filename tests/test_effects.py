"""napas_gpt.effects: the effect plug-in interface (Effect, StaticEffect, DynamicEffect,
SensorEffect, LoopState), its switches, the causality and memory rules of loop effects
(checked on the twin's real loop effects), trainable parameters and the parameter checks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch.func import functional_call

from napas_gpt import effects as fx
from napas_gpt.constants import AXIS_NAMES
from napas_gpt.effects import DTYPE, DynamicEffect, LoopState, SensorEffect, StaticEffect
from napas_gpt.errors import NapasError
from napas_gpt.twin.loop_effects import (
    ActuatorDelay,
    EddyDamping,
    ForceCrosstalk,
    GainError,
    SensorPeriodicError,
)

TS = 5e-4  # 2 kHz, the paper's loop rate


# ------------------------------------------------------------------ plug-ins of each kind
class Bump(StaticEffect):
    """A Gaussian bump in x: F = height exp(-(x / width)^2)."""

    name = "bump"
    defaults = {"height": 2.0, "width": 0.01}
    checks = {"width": fx.above(0.0, " m")}

    def force(self, w):
        return self.height * torch.exp(-((w[..., 0] / self.width) ** 2))


class Spring(DynamicEffect):
    """A spring -k q on the selected axes."""

    name = "spring"
    defaults = {"stiffness": 100.0, "axes": "z"}
    checks = {"axes": fx.named_axes}

    def force(self, state):
        return -self.stiffness * state.position * fx.axis_mask(self.axes, self.where)


class Encoder(SensorEffect):
    """A gain error of one axis' sensor: gain * q_axis on that axis."""

    name = "encoder"
    defaults = {"gain": 1e-3, "axis": "x"}
    checks = {"axis": fx.named_axis}

    def measurement_error(self, state):
        values = self.gain * state.position[..., AXIS_NAMES.index(self.axis)]
        return fx.on_axis(values, self.axis, state.position)


class Broken(DynamicEffect):
    """An effect whose term must never be evaluated while it is off."""

    name = "broken"

    def force(self, state):
        raise AssertionError("an effect that is off was evaluated")


def make_state(batch=2, samples=12, seed=0, *, requires_grad=False) -> LoopState:
    """Random loop signals (float64): positions around the um scale, acceleration as the
    documented backward difference."""
    gen = torch.Generator().manual_seed(seed)

    def rand(scale):
        return scale * torch.randn(batch, samples, 6, generator=gen, dtype=DTYPE)

    position, velocity, command = rand(1e-6), rand(1e-2), rand(5.0)
    if requires_grad:
        for x in (position, velocity, command):
            x.requires_grad_(True)
    acceleration = torch.cat([torch.zeros_like(velocity[:, :1]), velocity.diff(dim=1)], 1) / TS
    t = torch.arange(samples, dtype=DTYPE) * TS
    return LoopState(t, position, velocity, acceleration, command, TS)


def replace(state: LoopState, **signals) -> LoopState:
    return dataclasses.replace(state, **signals)


def w_inputs(n=7, seed=0):
    gen = torch.Generator().manual_seed(seed)
    w = 1e-5 * torch.randn(n, 8, generator=gen, dtype=DTYPE)
    w[:, 0] = torch.linspace(-0.02, 0.02, n, dtype=DTYPE)
    return w


# ------------------------------------------------------------------ construction
def test_each_kind_names_itself_and_stores_its_defaults():
    """kind is static/dynamic/sensor; defaults become attributes, overrides replace them."""
    assert (Bump.kind, Spring.kind, Encoder.kind) == ("static", "dynamic", "sensor")
    bump = Bump(height=3)
    assert bump.height == 3.0 and isinstance(bump.height, float) and bump.width == 0.01
    spring = Spring(axes=["rz", "x", "x"])
    assert spring.stiffness == 100.0 and spring.axes == ["x", "rz"]  # named_axes: sorted, unique
    assert Encoder(axis=1).axis == "y"  # named_axis: an index becomes its name
    assert (bump.enabled, bump.scale) == (True, 1.0)
    assert "enabled=True, scale=1.0" in repr(bump)
    assert "enabled=False, scale=2.5" in repr(Spring(enabled=False, scale=2.5))


def test_a_check_sees_the_value_the_name_and_where():
    """Effect.__init__ passes each value through its check as check(value, name, where)."""
    seen = []

    class Recorded(StaticEffect):
        name = "recorded"
        defaults = {"a": 1.0, "b": 2.0}
        checks = {"a": lambda value, name, where: seen.append((value, name, where)) or 10 * value}

    effect = Recorded(a=4.0)
    assert seen == [(4.0, "a", "effect recorded")]
    assert effect.a == 40.0 and effect.b == 2.0  # b: the default check, float()


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: Bump(width=0.0), "effect bump: width must be > 0 m, got 0.0"),
        (lambda: Bump(width=-1), "effect bump: width must be > 0 m, got -1"),
        (lambda: Bump(scale=float("nan")), "effect bump: scale must be finite, got nan"),
        (lambda: Spring(scale=float("inf")), "effect spring: scale must be finite, got inf"),
        (
            lambda: Spring(stiffness=float("inf")),
            "effect spring: stiffness must be finite, got inf",
        ),
        (
            lambda: Spring(stiffness="stiff"),
            "effect spring: stiffness must be a number, got 'stiff'",
        ),
        (lambda: Spring(axes="w"), "effect spring: unknown axis 'w'"),
        (lambda: Encoder(axis="all"), "effect encoder: expected one axis"),
        (lambda: ActuatorDelay(delay=-1e-3), "effect actuator_delay: delay must be >= 0 s"),
        (lambda: GainError(error=-1.0), "effect gain_error: error must be > -1"),
        (
            lambda: EddyDamping(characteristic_speed=0),
            "effect eddy_damping: characteristic_speed must be > 0 m/s",
        ),
        (lambda: SensorPeriodicError(period=0), "effect sensor_periodic_error: period must be > 0"),
    ],
)
def test_a_bad_parameter_is_a_one_line_napas_error_naming_it(make, message):
    """Bad parameters (a loop effect's must be finite numbers) raise a one-line NapasError
    saying which effect, which parameter and what is wrong."""
    with pytest.raises(NapasError) as err:
        make()
    assert str(err.value).startswith(message) and "\n" not in str(err.value)


@pytest.mark.parametrize("scale", ["big", None])
def test_a_non_number_scale_is_a_napas_error_naming_scale(scale):
    """scale must be a number: a string or None is a user error naming the effect and scale."""
    with pytest.raises(NapasError, match="^effect spring: scale"):
        Spring(scale=scale)


def test_an_unknown_keyword_is_a_type_error_naming_it():
    """A keyword not in defaults is rejected like a Python signature would."""
    with pytest.raises(TypeError, match="unexpected keyword argument 'stifness'"):
        Spring(stifness=1.0)


def test_loop_state_is_frozen_and_knows_its_batch():
    state = make_state(batch=3, samples=4)
    assert state.batch == 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.ts = 1.0


# ------------------------------------------------------------------ enabled and scale
SWITCHED = [
    (Bump, "w"),
    (Spring, "state"),
    (Encoder, "state"),
    (EddyDamping, "state"),
    (ForceCrosstalk, "state"),
    (ActuatorDelay, "state"),
    (GainError, "state"),
    (SensorPeriodicError, "state"),
]


def _input(kind):
    if kind == "w":
        return w_inputs()
    # y around 1 um so the periodic sensor error is not at a zero of its sine.
    state = make_state()
    return replace(state, position=state.position + 1e-6)


@pytest.mark.parametrize("cls, kind", SWITCHED, ids=[c.__name__ for c, _ in SWITCHED])
def test_scale_multiplies_the_output_and_off_is_exactly_zero(cls, kind):
    """forward = scale * term (linear in scale, sign included); enabled=False or scale=0
    give exact zeros of the output's shape and dtype."""
    x = _input(kind)
    base = cls()(x)
    assert base.abs().max() > 0  # the test is meaningless on an all-zero term
    for scale in (2.5, -0.5, 1e-3):
        assert torch.equal(cls(scale=scale)(x), scale * base)
    assert torch.allclose(cls(scale=0.7)(x) + cls(scale=0.3)(x), base, rtol=1e-12, atol=0)
    for off in (cls(enabled=False), cls(scale=0.0), cls(enabled=False, scale=3.0)):
        zero = off(x)
        assert zero.shape == base.shape and zero.dtype == DTYPE
        assert torch.count_nonzero(zero) == 0


def test_the_output_shapes_of_each_kind():
    """A static effect maps w (..., 8) to (...); loop effects return (B, T, 6)."""
    w = w_inputs(6).reshape(2, 3, 8)
    assert Bump()(w).shape == (2, 3) and Bump(enabled=False)(w).shape == (2, 3)
    state = make_state(batch=2, samples=5)
    assert Spring()(state).shape == (2, 5, 6) and Encoder()(state).shape == (2, 5, 6)


def test_an_effect_that_is_off_is_not_evaluated():
    """Off (disabled or scale 0) means the term is not computed at all (it may be costly)."""
    state = make_state()
    for off in (Broken(enabled=False), Broken(scale=0.0)):
        assert torch.count_nonzero(off(state)) == 0
    with pytest.raises(AssertionError, match="was evaluated"):
        Broken()(state)


def test_a_sensor_effect_returns_its_measurement_error_and_a_spring_its_force():
    """SensorEffect's forward goes through measurement_error, DynamicEffect's through force."""
    state = make_state()
    error = Encoder(gain=2e-3, axis="y")(state)
    assert torch.equal(error[..., 1], 2e-3 * state.position[..., 1])
    assert torch.count_nonzero(error[..., [0, 2, 3, 4, 5]]) == 0
    force = Spring(stiffness=10.0, axes=["x", "z"])(state)
    assert torch.equal(force[..., [0, 2]], -10.0 * state.position[..., [0, 2]])
    assert torch.count_nonzero(force[..., [1, 3, 4, 5]]) == 0


# ------------------------------------------------------------------ causality and memory
REAL = [
    EddyDamping(),
    ForceCrosstalk(),
    ActuatorDelay(),
    GainError(),
    SensorPeriodicError(),
    ActuatorDelay(delay=1.25e-3, axes=["y", "z"]),  # 2.5 samples: fractional
    EddyDamping(in_plane_drag=False),
]
REAL_IDS = [f"{e.name}-{i}" for i, e in enumerate(REAL)]
SIGNALS = ("position", "velocity", "acceleration", "command")


def _perturbed(state: LoopState, samples, seed=1) -> LoopState:
    """``state`` with every loop signal changed (by O(1) of its scale) at ``samples``."""
    gen = torch.Generator().manual_seed(seed)
    out = {}
    for name in SIGNALS:
        x = getattr(state, name).clone()
        scale = x.abs().max()
        x[:, samples] += scale * torch.randn(x[:, samples].shape, generator=gen, dtype=DTYPE)
        out[name] = x
    return replace(state, **out)


@pytest.mark.parametrize("effect", REAL, ids=REAL_IDS)
def test_real_loop_effects_are_causal(effect):
    """Changing the signals after sample k leaves outputs 0..k exactly unchanged (and the
    change does reach the outputs after k, so the perturbation is not a no-op)."""
    state = make_state(samples=10)
    base = effect(state)
    for k in (0, 3, 8):
        later = effect(_perturbed(state, slice(k + 1, None)))
        assert torch.equal(later[:, : k + 1], base[:, : k + 1])
        assert not torch.equal(later, base)


@pytest.mark.parametrize("effect", REAL, ids=REAL_IDS)
def test_real_loop_effects_need_only_their_history(effect):
    """history_samples h is honoured: sample k's output does not change when everything
    before k - h + 1 changes, and the effect evaluated on the window k - h + 1 .. k alone
    gives the same sample k."""
    state = make_state(samples=12)
    h = effect.history_samples(TS)
    assert 1 <= h <= 6
    base = effect(state)
    for k in (h, 7, 11):
        start = k - h + 1
        earlier = effect(_perturbed(state, slice(0, start)))
        assert torch.equal(earlier[:, k], base[:, k])
        window = replace(
            state,
            t=state.t[start : k + 1],
            **{name: getattr(state, name)[:, start : k + 1] for name in SIGNALS},
        )
        assert torch.allclose(effect(window)[:, -1], base[:, k], rtol=1e-14, atol=0)


def test_history_samples_of_the_real_effects():
    """Memoryless effects need 1 sample; the delay floor(tau / Ts) + 2 (its interpolation
    reaches one sample further back); the fractional one really uses its oldest sample."""
    for effect in (EddyDamping(), ForceCrosstalk(), GainError(), SensorPeriodicError()):
        assert effect.history_samples(TS) == 1
    assert ActuatorDelay().history_samples(TS) == 4  # 1 ms = 2 samples at 2 kHz
    assert ActuatorDelay(delay=0.0).history_samples(TS) == 2
    delay = ActuatorDelay(delay=1.25e-3)
    h = delay.history_samples(TS)
    assert h == 4
    state = make_state(samples=10)
    k = 9
    oldest = delay(_perturbed(state, [k - h + 1]))
    assert not torch.equal(oldest[:, k], delay(state)[:, k])


@pytest.mark.parametrize("effect", REAL, ids=REAL_IDS)
def test_the_stage_rested_before_the_first_sample(effect):
    """Signals before the first sample are taken as constant: prepending copies of sample
    0 (velocity constant, so zero acceleration there) leaves every output unchanged."""
    state = make_state(samples=8)
    pad = 5

    def padded(x):
        return torch.cat([x[:, :1].expand(-1, pad, -1), x], dim=1)

    longer = replace(
        state,
        t=torch.arange(-pad, 8, dtype=DTYPE) * TS,
        position=padded(state.position),
        velocity=padded(state.velocity),
        acceleration=torch.cat(
            [torch.zeros_like(state.acceleration[:, :pad]), state.acceleration], 1
        ),
        command=padded(state.command),
    )
    assert torch.allclose(effect(longer)[:, pad:], effect(state), rtol=1e-14, atol=0)


def test_the_delay_applies_the_held_command_late():
    """A whole-sample delay n returns u[k - n] - u[k] (u[0] before the start); a
    fractional one interpolates (1 - f) u[k - n] + f u[k - n - 1]: independent numpy."""
    state = make_state(batch=1, samples=9)
    u = state.command[0].numpy()
    k = np.arange(9)

    def held(n):
        return u[np.clip(k - n, 0, None)]

    whole = ActuatorDelay(delay=2 * TS)(state)[0].numpy()
    np.testing.assert_allclose(whole, held(2) - u, rtol=0, atol=1e-12)
    frac = ActuatorDelay(delay=1.25e-3, axes="z")(state)[0].numpy()
    expected = 0.5 * held(2) + 0.5 * held(3) - u
    np.testing.assert_allclose(frac[:, 2], expected[:, 2], rtol=0, atol=1e-12)
    assert np.count_nonzero(frac[:, [0, 1, 3, 4, 5]]) == 0


# ------------------------------------------------------------------ trainable parameters
def test_trainable_turns_floats_into_float64_parameters():
    """trainable returns registered float64 Parameters with the old values; asking again
    returns the same objects; the output then depends on them (a gradient flows)."""
    effect = EddyDamping(damping=30.0, drag=10.0)
    damping, drag = effect.trainable("damping", "drag")
    assert isinstance(damping, torch.nn.Parameter) and damping.dtype == DTYPE
    assert damping.item() == 30.0 and drag.item() == 10.0
    assert dict(effect.named_parameters()) == {"damping": damping, "drag": drag}
    (again,) = effect.trainable("damping")
    assert again is damping
    state = make_state()
    effect(state).pow(2).sum().backward()
    assert damping.grad is not None and drag.grad is not None
    assert damping.grad.item() != 0.0 and drag.grad.item() != 0.0
    assert effect.characteristic_speed == 2.0 and not isinstance(
        effect.characteristic_speed, torch.Tensor
    )


@pytest.mark.parametrize(
    "effect, name",
    [
        (ActuatorDelay(), "axes"),
        (EddyDamping(), "in_plane_drag"),
        (GainError(), "no_such_parameter"),
        (SensorPeriodicError(), "axis"),
    ],
)
def test_trainable_refuses_what_is_not_a_float(effect, name):
    """Lists, flags, names and missing attributes are not float parameters: a one-line
    NapasError naming the effect and the parameter."""
    with pytest.raises(
        NapasError, match=f"^effect {effect.name}: '{name}' is not a float parameter$"
    ):
        effect.trainable(name)
    assert list(effect.parameters()) == []


GRADCHECK = [
    (EddyDamping(), {"damping": 40.0, "drag": 20.0, "characteristic_speed": 2.0}),
    (ForceCrosstalk(), {"x_to_z": 0.02, "y_to_z": -0.015}),
    (ActuatorDelay(delay=1.25e-3), {"delay": 1.25e-3}),
    (GainError(axes="all"), {"error": 0.01}),
    # O(1) values: finite differences of a 5 nm / 316 nm sine are meaningless.
    (
        SensorPeriodicError(amplitude=0.5, period=2.0, phase=0.3),
        {"amplitude": 0.5, "period": 2.0, "phase": 0.3},
    ),
]


@pytest.mark.parametrize("effect, values", GRADCHECK, ids=[e.name for e, _ in GRADCHECK])
def test_gradients_of_the_trainable_parameters_and_the_signals(effect, values):
    """torch.autograd.gradcheck (float64) of the output w.r.t. the trainable parameters
    and the loop signals: the gradients a fit or a replay relies on are right."""
    effect.trainable(*values)
    state = make_state(batch=1, samples=6)
    if isinstance(effect, SensorPeriodicError):
        state = replace(state, position=state.position * 1e6)  # O(1) positions
    params = tuple(torch.tensor(v, dtype=DTYPE, requires_grad=True) for v in values.values())
    signals = tuple(getattr(state, n).clone().requires_grad_(True) for n in SIGNALS)

    def f(*inputs):
        named = dict(zip(values, inputs[: len(values)]))
        s = replace(state, **dict(zip(SIGNALS, inputs[len(values) :])))
        return functional_call(effect, named, (s,))

    assert torch.autograd.gradcheck(f, params + signals)


# ------------------------------------------------------------------ axis helpers and checks
def test_parse_axes_accepts_all_names_and_indices():
    """'all', one name, names and (numpy) indices give sorted unique axis indices."""
    assert fx.parse_axes("all", "here") == (0, 1, 2, 3, 4, 5)
    assert fx.parse_axes("z", "here") == (2,)
    assert fx.parse_axes(["rz", "x", "x", 2], "here") == (0, 2, 5)
    assert fx.parse_axes(np.array([4, 1]), "here") == (1, 4)
    assert fx.parse_axes(("ry",), "here") == (4,)
    assert fx.parse_axis("rx", "here") == 3 and fx.parse_axis(5, "here") == 5


@pytest.mark.parametrize(
    "axes, message",
    [
        ("w", "here: unknown axis 'w'"),
        (["x", "q"], "here: unknown axis 'q'"),
        ([6], "here: bad axis 6"),
        ([-1], "here: bad axis -1"),
        ([2.0], "here: bad axis 2.0"),
        ([True], "here: bad axis True"),  # a YAML 'yes' is not axis 1 (y)
        ([], "here: no axes selected"),
        (3, "here: axes must be 'all', a name or a list, got 3"),
    ],
)
def test_parse_axes_errors_name_where_and_what(axes, message):
    with pytest.raises(NapasError) as err:
        fx.parse_axes(axes, "here")
    assert str(err.value).startswith(message)


def test_parse_axis_wants_exactly_one():
    with pytest.raises(NapasError, match="^here: expected one axis of .*got 'all'$"):
        fx.parse_axis("all", "here")


def test_axis_mask_and_on_axis():
    """axis_mask is a float64 0/1 mask; on_axis puts (B, T) values into one column of a
    zero (B, T, 6) tensor, differentiably."""
    mask = fx.axis_mask(["x", "rz"], "here")
    assert mask.dtype == DTYPE and mask.tolist() == [1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    like = torch.ones(2, 3, 6, dtype=DTYPE)
    values = torch.arange(6, dtype=DTYPE).reshape(2, 3).requires_grad_(True)
    out = fx.on_axis(values, "ry", like)
    assert out.shape == (2, 3, 6) and torch.equal(out[..., 4], values.detach())
    assert torch.count_nonzero(out[..., [0, 1, 2, 3, 5]]) == 0
    out.sum().backward()
    assert torch.equal(values.grad, torch.ones(2, 3, dtype=DTYPE))


def test_parameter_checks():
    """above's strict and inclusive bounds, its message with the unit; the name checks;
    flag."""
    strict, inclusive = fx.above(0.0, " s"), fx.above(0.0, " s", inclusive=True)
    assert strict(0.5, "tau", "where") == 0.5 and inclusive(0, "tau", "where") == 0.0
    with pytest.raises(NapasError, match=r"^where: tau must be > 0 s, got 0$"):
        strict(0, "tau", "where")
    with pytest.raises(NapasError, match=r"^where: tau must be >= 0 s, got -0.1$"):
        inclusive(-0.1, "tau", "where")
    with pytest.raises(NapasError, match="^where: tau must be finite"):
        strict(float("inf"), "tau", "where")
    assert fx.named_axes("all", "a", "w") == list(AXIS_NAMES)
    assert fx.named_axes([5, "x"], "a", "w") == ["x", "rz"]
    assert fx.named_axis(2, "a", "w") == "z"
    assert fx.flag(1, "f", "w") is True and fx.flag(0, "f", "w") is False
