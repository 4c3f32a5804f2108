"""geometry's fixed-length tuples: plain floats, exactly three or four of them."""

import numpy as np
import pytest

from vo_mrcl.geometry import float3, float4


def test_float3_and_float4_give_plain_floats_of_the_values() -> None:
    p = float3(np.array([1.5, -2.0, 3.25], dtype=np.float32))
    q = float4([0, 0, 0.6, np.float64(0.8)])
    assert p == (1.5, -2.0, 3.25)
    assert q == (0.0, 0.0, 0.6, 0.8)
    assert all(type(v) is float for v in (*p, *q))


@pytest.mark.parametrize("values", [[1.0, 2.0], [1.0, 2.0, 3.0, 4.0]])
def test_float3_rejects_other_lengths(values: list[float]) -> None:
    with pytest.raises(ValueError):
        float3(values)


def test_float4_rejects_other_lengths() -> None:
    with pytest.raises(ValueError):
        float4([0.0, 0.0, 1.0])
