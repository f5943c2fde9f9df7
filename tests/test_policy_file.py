"""Policy files: round trip, and every way a file can be wrong is one InputError."""

from __future__ import annotations

import json
import struct
import zipfile

import numpy as np
import pytest

from shared.errors import InputError
from shared.policy import NumpyPolicy, load_policy, save_policy
from learner.td3 import TD3


def test_round_trip_gives_the_same_actions(tmp_path):
    w = TD3().policy_weights(version=12)
    save_policy(tmp_path / "p.npz", w)
    back = load_policy(tmp_path / "p.npz")
    assert back.version == 12 and back.digest() == w.digest()
    obs = np.random.default_rng(0).random(20, dtype=np.float32)
    assert NumpyPolicy(back).act(obs) == NumpyPolicy(w).act(obs)


def _rewrite(path, header=None, **arrays):
    with np.load(path) as f:
        data = {k: f[k] for k in f.files}
    if header is not None:
        data["header"] = np.array(json.dumps(header))
    data.update(arrays)
    np.savez(path, **data)


def test_bad_files_are_input_errors(tmp_path):
    p = tmp_path / "p.npz"
    w = TD3().policy_weights(version=1)
    with pytest.raises(InputError, match="no such"):
        load_policy(tmp_path / "missing.npz")
    p.write_bytes(b"garbage")
    with pytest.raises(InputError, match="p.npz"):
        load_policy(p)
    save_policy(p, w)
    _rewrite(p, **{"l1.weight": np.zeros((100, 100), np.float32)})          # edited weights
    with pytest.raises(InputError, match="sha256"):
        load_policy(p)
    save_policy(p, w)
    _rewrite(p, **{"l0.weight": np.zeros((100, 21), np.float32)})            # wrong shape
    with pytest.raises(InputError, match="shape"):
        load_policy(p)
    save_policy(p, w)
    _rewrite(p, **{"l0.bias": np.full(100, np.nan, np.float32)})
    with pytest.raises(InputError, match="non-finite"):
        load_policy(p)
    # an array header numpy cannot parse (its tokenizer's own error, found by the fuzzer)
    head = b"{'descr': '<U256', 'fortran_order': False, 'shape': (), ".ljust(117) + b"\n"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("header.npy", b"\x93NUMPY\x01\x00" + struct.pack("<H", len(head)) + head + bytes(512))
    with pytest.raises(InputError, match="cannot read policy"):
        load_policy(p)
    save_policy(p, w)
    _rewrite(p, header={"format": "something-else"})
    with pytest.raises(InputError, match="not a viable policy"):
        load_policy(p)
