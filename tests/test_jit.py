"""The numeric code compiles one way (shared/jit.py): numba, cached per version of the
compiled sources, numpy's error model."""

import math
import os
import re
import time
from pathlib import Path

import numpy as np

import shared.jit
from shared.jit import COMPILED_PACKAGES, cache_dir, direct, jit, source_digest

ROOT = Path(__file__).resolve().parents[1]


def test_the_numeric_code_compiles_only_through_shared_jit_and_only_in_the_digested_packages():
    sources = [path for path in sorted(ROOT.rglob("*.py")) if not {".venv", "tests"} & set(path.relative_to(ROOT).parts)]
    stray = [f"{path.relative_to(ROOT)}:{n}" for path in sources if path.name != "jit.py"
             for n, line in enumerate(path.read_text().splitlines(), 1) if re.search(r"\bnjit\b|numba\.jit\b", line)]
    assert not stray, stray
    outside = [str(path.relative_to(ROOT)) for path in sources if "from shared.jit import" in path.read_text()
               and path.relative_to(ROOT).parts[0] not in COMPILED_PACKAGES]
    assert not outside, outside        # (an edit there would not give its callers a fresh cache)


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
    (tmp_path / "shared" / ".#model.py").symlink_to(tmp_path / "gone")   # an editor's lock: not a source
    assert source_digest(tmp_path) == before
    digests = {before}
    for package in COMPILED_PACKAGES:                               # e.g. the vehicle model: a new one
        (tmp_path / package / "model.py").write_text(f"K = '{package}'\n")
        digests.add(source_digest(tmp_path))
    (tmp_path / "kernels" / "added.py").write_text("")
    digests.add(source_digest(tmp_path))
    assert len(digests) == len(COMPILED_PACKAGES) + 2


def _cached_twice(a):
    return 2.0 * a


def test_compiled_code_is_cached_in_this_versions_folder():
    compiled = jit(_cached_twice)
    assert compiled(1.5) == 3.0
    assert list(Path(cache_dir()).rglob("*_cached_twice*.nbi"))


def test_old_versions_are_removed_and_nothing_else(tmp_path):
    day = 24 * 3600
    versions = [tmp_path / f"{i:016x}" for i in range(12)]
    for age, folder in enumerate(versions):       # the first is the newest; all but it over a day old
        folder.mkdir()
        os.utime(folder, (time.time() - age * 2 * day,) * 2)
    other = tmp_path / "someone_elses_cache"
    other.mkdir()
    os.utime(other, (time.time() - 100 * day,) * 2)
    shared.jit._prune(tmp_path, versions[0])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([other.name] + [v.name for v in versions[:8]])


def test_versions_opened_within_a_day_are_kept_however_many(tmp_path):
    versions = [tmp_path / f"{i:016x}" for i in range(12)]
    for age, folder in enumerate(versions):       # other checkouts, all in use today
        folder.mkdir()
        os.utime(folder, (time.time() - age * 60,) * 2)
    shared.jit._prune(tmp_path, versions[0])
    assert len(list(tmp_path.iterdir())) == 12


def test_without_a_folder_to_write_nothing_is_cached_and_the_code_still_compiles(tmp_path, monkeypatch):
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(blocked))
    assert shared.jit.cache_dir.__wrapped__() is None
    monkeypatch.setattr(shared.jit, "cache_dir", lambda: None)
    compiled = jit(_cached_twice)
    assert compiled(2.0) == 4.0
    assert type(compiled._cache).__name__ == "NullCache"
