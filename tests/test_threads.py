"""napas_gpt.threads: the thread count is set for the block and restored, even on an error."""

from __future__ import annotations

import pytest
import torch

from napas_gpt.threads import torch_threads


def test_the_count_is_set_and_restored_even_on_an_error():
    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), torch_threads(1):
        raise RuntimeError("inside")
    assert torch.get_num_threads() == before
    with torch_threads(0):  # 0: unchanged
        assert torch.get_num_threads() == before


@pytest.mark.parametrize("count", [-3, 1.5, "two"])
def test_a_bad_count_is_one_line(count):
    from napas_gpt.errors import NapasError

    with pytest.raises(NapasError, match="the thread count: threads must be a whole number"):
        with torch_threads(count):
            pass
