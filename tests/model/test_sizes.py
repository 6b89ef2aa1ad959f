"""`model.sizes.check_net_size`: the one net-size check of the export, the evaluation and the CLIs."""

from __future__ import annotations

import pytest

from model.sizes import DEFAULT_NET_SIZE, SIZE_MULTIPLE, check_net_size


def test_multiples_of_64_pass_as_ints() -> None:
    assert check_net_size(DEFAULT_NET_SIZE) == (384, 1280)
    assert check_net_size((SIZE_MULTIPLE, 2 * SIZE_MULTIPLE)) == (64, 128)


@pytest.mark.parametrize("size", [(0, 128), (64, -64), (100, 128), (64, 130)])
def test_other_sizes_raise_with_the_values(size: tuple[int, int]) -> None:
    with pytest.raises(ValueError, match=f"multiples of 64, got {size[0]}x{size[1]}$"):
        check_net_size(size)
