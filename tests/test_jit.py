"""The numeric code compiles one way (shared/jit.py): numba, cached per version of the
compiled sources, numpy's error model."""

import math
import re
from pathlib import Path

import numpy as np

from shared.jit import COMPILED_PACKAGES, cache_dir, direct, jit, source_digest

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


def test_the_cache_folder_changes_with_any_compiled_source_and_only_those(tmp_path):
    for package in (*COMPILED_PACKAGES, "learner"):
        (tmp_path / package).mkdir()
        (tmp_path / package / "model.py").write_text("K = 1\n")
    before = source_digest(tmp_path)
    (tmp_path / "learner" / "model.py").write_text("K = 2\n")      # not compiled: the same cache
    assert source_digest(tmp_path) == before
    (tmp_path / "shared" / "model.py").write_text("K = 2\n")       # e.g. the vehicle model: a new one
    assert source_digest(tmp_path) != before


def _cached_twice(a):
    return 2.0 * a


def test_compiled_code_is_cached_in_this_versions_folder():
    compiled = jit(_cached_twice)
    assert compiled(1.5) == 3.0
    assert list(Path(cache_dir()).rglob("*_cached_twice*.nbi"))
