"""The numeric code compiles one way (shared/jit.py): numba, cached, numpy's error model."""

import math
import re
from pathlib import Path

import numpy as np

from shared.jit import direct, jit

ROOT = Path(__file__).resolve().parents[1]


def test_the_car_side_compiles_only_through_shared_jit():
    stray = [f"{path.relative_to(ROOT)}:{n}" for folder in ("shared", "kernels", "vehicle")
             for path in sorted((ROOT / folder).rglob("*.py")) if path.name != "jit.py"
             for n, line in enumerate(path.read_text().splitlines(), 1) if re.search(r"\bnjit\b|numba\.jit\b", line)]
    assert not stray, stray


def test_a_division_by_zero_gives_inf_instead_of_raising():
    divide = jit(cache=False)(lambda a, b: a / b)
    assert divide(1.0, 0.0) == math.inf and divide(3.0, 2.0) == 1.5


def test_direct_is_the_compiled_function_for_those_types():
    def scale(a, k):
        return a * k

    compiled = jit(cache=False)(scale)
    args = (np.arange(3.0), 2.0)
    fast = direct(compiled, args)
    assert np.array_equal(fast(*args), compiled(*args)) and np.array_equal(fast(*args), [0.0, 2.0, 4.0])
    assert len(compiled.signatures) == 1          # the one the dispatcher itself uses: nothing compiled twice
