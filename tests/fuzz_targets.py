"""Fuzz targets: every decoder of outside input, each with good seed inputs, the one
error type it documents, and a reason for each refusal.  Shared by tests/test_fuzz.py
(hypothesis, bounded time, in CI) and benchmarks/fuzz.py (random mutations for N
minutes).

A target takes bytes and either decodes them or raises its documented error; anything
else (another exception, a hang) is a bug.  Formats sealed with a checksum (kernel
files, checkpoints) also get a *resealed* target: the mutated contents with their
checksums made right again, so the fuzzer reaches the validation behind the checksum.

    targets = make_targets(workdir)              # {name: Target}
    reason = targets["kernel_file"].check(data)  # None: decoded; else the refusal's reason
"""

from __future__ import annotations

import hashlib
import io
import json
import random
import re
import signal
import struct
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from shared.errors import InputError
from shared.messages import Ack, MessageError, ReplayStatus, Telemetry, VersionGate
import shared.messages as m

HANG_S = 10.0           # one input taking longer than this is a hang (the slowest decoder takes ~10 ms)


class Hang(Exception):
    pass


@dataclass
class Target:
    name: str
    seeds: list[bytes]
    decode: Callable[[bytes], object]
    errors: tuple[type[BaseException], ...]
    reason: Callable[[BaseException], str]
    seeds_decode: bool = True       # False: a seed only picks a mutation (the target makes the input)

    def check(self, data: bytes) -> str | None:
        """Decode `data`: None if it decoded, the reason if it was refused.  Any other
        exception propagates (a crash); an input running past HANG_S raises Hang."""
        with _deadline(HANG_S):
            try:
                self.decode(data)
            except self.errors as e:
                return f"{type(e).__name__}: {self.reason(e)}"
        return None


@contextmanager
def _deadline(seconds: float):
    def expire(*_):
        raise Hang(f"no answer in {seconds} s")
    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def input_reason(e: InputError) -> str:
    """An InputError's problem with numbers and quoted values blanked: a countable reason."""
    text = re.sub(r"'[^']*'|\"[^\"]*\"", "'…'", e.problem)
    return re.sub(r"(?<![A-Za-z])-?\d[\d.e+-]*", "N", text)[:80]


# ------------------------------------------------------------------------ mutation
INTERESTING = [b"0", b"-1", b"1e308", b"-1e308", b"nan", b"inf", b"-inf", b"NaN", b"2147483648",
               b"18446744073709551616", b"1e-320", b"", b"null", b"true", b"[]", b"{}", b'"x"', b"9" * 40]
INTERESTING_BYTES = [b"\x00", b"\xff", b"\x7f", b"\x80", b"\x00\x00\x00\x80", b"\xff\xff\xff\xff",
                     b"\x00\x00\xc0\x7f", b"\x00\x00\x80\x7f", b"\xff\xff\xff\x7f"]
_NUMBER = re.compile(rb"-?\d+(\.\d+)?([eE][+-]?\d+)?")


def mutate(data: bytes, rng: random.Random, others: list[bytes] = ()) -> bytes:
    """One to four random edits: flip, overwrite with an interesting value, insert, delete,
    duplicate, truncate, splice with another seed, replace a number in text."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(9)
        n = len(out)
        i = rng.randrange(n + 1)
        if op == 0 and n:                                       # flip bits
            out[min(i, n - 1)] ^= 1 << rng.randrange(8)
        elif op == 1 and n:                                     # random byte
            out[min(i, n - 1)] = rng.randrange(256)
        elif op == 2:                                           # interesting bytes
            v = rng.choice(INTERESTING_BYTES)
            out[i:i + len(v)] = v
        elif op == 3:                                           # insert random bytes
            out[i:i] = rng.randbytes(rng.choice((1, 2, 4, 8, 64)))
        elif op == 4 and n:                                     # delete a slice
            del out[i:i + rng.choice((1, 4, 16, 256))]
        elif op == 5 and n:                                     # duplicate a slice
            j = rng.randrange(n)
            out[i:i] = out[j:j + rng.choice((1, 8, 64, 512))]
        elif op == 6:                                           # truncate
            del out[i:]
        elif op == 7 and others:                                # splice another seed's tail
            other = rng.choice(others)
            out = out[:i] + other[rng.randrange(len(other) + 1):]
        else:                                                   # a number in text -> an interesting one
            numbers = list(_NUMBER.finditer(bytes(out)))
            if numbers:
                hit = rng.choice(numbers)
                out[hit.start():hit.end()] = rng.choice(INTERESTING)
    return bytes(out)


# ------------------------------------------------------------------------ the targets
def make_targets(workdir: str | Path) -> dict[str, Target]:
    """Every decoder's target; file formats get their seed files made under `workdir`."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    targets = [*_message_targets(), *_cdr_targets(), _config_target(workdir), *_map_targets(workdir),
               *_kernel_targets(workdir), _policy_file_target(workdir), *_checkpoint_targets(workdir)]
    return {t.name: t for t in targets}


def _message_targets() -> list[Target]:
    from wire_util import STREAM, make_batch, make_weights

    gate = VersionGate(3)                           # weights up to version 3 were taken: older ones are stale

    def policy(data):
        m.decode_policy(data, gate)                 # (the gate is not advanced: each input is judged alone)

    reason = lambda e: e.reason                     # noqa: E731
    telemetry = Telemetry("car1", 7, 1.5, (1.0, 2.0, 0.3), 2.0, 0.1, -0.2, False, 3,
                          scan=np.linspace(0.5, 10, 64).astype(np.float32))
    return [
        Target("experience", [m.encode_experience(make_batch(n=n)) for n in (1, 3)],
               lambda d: m.decode_experience(d, obs_dim=20), (MessageError,), reason),
        Target("policy_weights", [m.encode_policy(make_weights(v)) for v in (4, 5)], policy, (MessageError,), reason),
        Target("ack", [m.encode_ack(Ack("car1", STREAM, 41)), m.encode_ack(Ack("car1", STREAM, 41, 97))], m.decode_ack, (MessageError,), reason),
        Target("replay_reply", [m.encode_replay_status(ReplayStatus("car1", STREAM, 20, 80, 60)),
                                m.encode_experience(make_batch(n=1))],
               m.decode_replay_reply, (MessageError,), reason),
        Target("telemetry", [m.encode_telemetry(telemetry)], m.decode_telemetry, (MessageError,), reason),
    ]


def _cdr_targets() -> list[Target]:
    from vehicle.ros2 import cdr

    reason = lambda e: re.sub(r"\d+", "N", str(e))[:80]      # noqa: E731
    scan = cdr.encode_scan(np.linspace(0.5, 10, 1080), -2.35, 4.7 / 1079, 12.5)
    return [
        Target("cdr_scan", [scan, cdr.encode_scan(np.full(16, 3.0), -1.0, 2.0 / 15, 1.0)],
               cdr.decode_scan, (cdr.CdrError,), reason),
        Target("cdr_odometry", [cdr.encode_odometry(1.0, 2.0, 0.5, 3.0, 12.5, yaw_rate=0.1)],
               cdr.decode_odometry, (cdr.CdrError,), reason),
        Target("cdr_drive", [cdr.encode_drive(0.2, 4.0, 12.5)], cdr.decode_drive, (cdr.CdrError,), reason),
    ]


def _file_decoder(path: Path, load: Callable[[Path], object]) -> Callable[[bytes], object]:
    def decode(data: bytes):
        path.write_bytes(data)
        return load(path)
    return decode


def _config_target(workdir: Path) -> Target:
    from shared.zenoh_session import load_config

    templates = Path(__file__).resolve().parents[1] / "deploy" / "templates"
    seeds = [p.read_bytes() for p in sorted(templates.glob("*.json5"))]
    seeds.append(b'{ metadata: { viable: { fleet: "lab", car: "car7", root: "viable" } }, mode: "peer",\n'
                 b'  listen: { endpoints: ["tcp/127.0.0.1:0"] }, scouting: { multicast: { enabled: false } } }\n')
    target = Target("zenoh_config", seeds, _file_decoder(workdir / "node.json5", load_config), (InputError,),
                    input_reason)
    target.seeds = [s for s in seeds if target.check(s) is None]     # templates with placeholders left out
    return target


def _map_targets(workdir: Path) -> list[Target]:
    """A small ring map (YAML, PNG, CSV): each file fuzzed with the other two good."""
    from PIL import Image

    from shared.track import load_track

    d = workdir / "map"
    d.mkdir(exist_ok=True)
    n = 60
    yy, xx = np.mgrid[0:n, 0:n]
    r = np.hypot(xx - n / 2, yy - n / 2)
    pixels = np.where((r > 15) & (r < 27), 255, 0).astype(np.uint8)
    png = io.BytesIO()
    Image.fromarray(pixels).save(png, format="PNG")
    yaml = b"image: ring.png\nresolution: 0.1\norigin: [-3.0, -3.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\n" \
           b"free_thresh: 0.196\n"
    a = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    csv = "# x_m, y_m, w_tr_right_m, w_tr_left_m\n" + "".join(
        f"{2.1 * np.cos(t):.4f},{2.1 * np.sin(t):.4f},0.5,0.5\n" for t in a)
    good = {"ring.yaml": yaml, "ring.png": png.getvalue(), "ring_centerline.csv": csv.encode()}

    def target(name: str, kind: str) -> Target:
        def decode(data: bytes):
            for file, content in good.items():
                (d / file).write_bytes(data if file == name else content)
            return load_track(d / "ring.yaml")
        return Target(f"map_{kind}", [good[name]], decode, (InputError,), input_reason)

    return [target("ring.yaml", "yaml"), target("ring.png", "png"), target("ring_centerline.csv", "csv")]


def _kernel_targets(workdir: Path) -> list[Target]:
    from kernels import KernelParams, build_kernel, load_kernel, save_kernel
    from kernels.file import _PREAMBLE, _ALIGN
    from tests.conftest import ring_track

    track = ring_track(outer=3.0, inner=2.0, resolution=0.1)
    path = workdir / "ring.kernel"
    save_kernel(build_kernel(track, KernelParams(cells_per_m=10, headings=8, modes=3, checks=2)), path)
    seed = path.read_bytes()
    target_path = workdir / "fuzzed.kernel"

    def resealed(data: bytes):
        """Mutated header JSON with its checksum, length and alignment made right."""
        magic, version, n, _ = _PREAMBLE.unpack_from(seed)
        start = -(-(_PREAMBLE.size + n) // _ALIGN) * _ALIGN
        head = data
        new_start = -(-(_PREAMBLE.size + len(head)) // _ALIGN) * _ALIGN
        blob = _PREAMBLE.pack(magic, version, len(head), hashlib.sha256(head).digest()) + head
        blob += b"\0" * (new_start - len(blob)) + seed[start:]
        target_path.write_bytes(blob)
        return load_kernel(target_path)

    _, _, n, _ = _PREAMBLE.unpack_from(seed)
    header = seed[_PREAMBLE.size:_PREAMBLE.size + n]
    return [Target("kernel_file", [seed], _file_decoder(target_path, load_kernel), (InputError,), input_reason),
            Target("kernel_header_resealed", [header], resealed, (InputError,), input_reason)]


def _policy_file_target(workdir: Path) -> Target:
    from shared.policy import load_policy, save_policy
    from wire_util import make_weights

    path = workdir / "seed_policy.npz"
    save_policy(path, make_weights(5))
    return Target("policy_file", [path.read_bytes()], _file_decoder(workdir / "policy.npz", load_policy),
                  (InputError,), input_reason)


def _checkpoint_targets(workdir: Path) -> list[Target]:
    import torch

    from learner.replay import ReplayBuffer
    from learner.td3 import _ENVELOPE, CHECKPOINT_MAGIC, CHECKPOINT_VERSION, TD3, TD3Config, load_checkpoint, \
        save_checkpoint

    cfg = TD3Config(hidden=(8, 8), buffer_size=64, batch_size=4, learning_starts=4)
    replay = ReplayBuffer(cfg.buffer_size, cfg.obs_size)
    rng = np.random.default_rng(0)
    for _ in range(10):
        replay.add(rng.random(cfg.obs_size, dtype=np.float32), 0.1, 1.0, rng.random(cfg.obs_size, dtype=np.float32),
                   0.99)
    path = workdir / "seed.pt"
    save_checkpoint(path, TD3(cfg), replay, {"version": 3})
    seed = path.read_bytes()
    target_path = workdir / "checkpoint.pt"

    def sealed(payload: bytes) -> bytes:
        return _ENVELOPE.pack(CHECKPOINT_MAGIC, CHECKPOINT_VERSION, len(payload),
                              hashlib.sha256(payload).digest()) + payload

    state = torch.load(io.BytesIO(seed[_ENVELOPE.size:]), weights_only=True)
    leaves = list(_leaves(state))

    def contents(data: bytes):
        """A checkpoint whose contents (one value of the saved state, chosen and replaced
        as `data` says) are wrong but sealed right: the checks behind the sha256."""
        pick = random.Random(data)
        keys = pick.choice(leaves)
        changed = _replace(state, keys, _odd_value(pick))
        buffer = io.BytesIO()
        torch.save(changed, buffer)
        target_path.write_bytes(sealed(buffer.getvalue()))
        return load_checkpoint(target_path)

    def resealed(data: bytes):
        target_path.write_bytes(sealed(data))
        return load_checkpoint(target_path)

    return [Target("checkpoint", [seed], _file_decoder(target_path, load_checkpoint), (InputError,), input_reason),
            Target("checkpoint_resealed", [seed[_ENVELOPE.size:]], resealed, (InputError,), input_reason),
            Target("checkpoint_contents", [bytes([i]) for i in range(8)], contents, (InputError,), input_reason,
                   seeds_decode=False)]


def _leaves(obj, keys=()):
    if isinstance(obj, dict) and obj:
        for k, v in obj.items():
            yield from _leaves(v, (*keys, k))
    else:
        yield keys


def _replace(obj, keys, value):
    if not keys:
        return value
    return {**obj, keys[0]: _replace(obj[keys[0]], keys[1:], value)}


def _odd_value(rng: random.Random):
    import torch

    return rng.choice([None, -1, 0, 1 << 40, float("nan"), float("inf"), "x", [], {}, [1, 2], True,
                       torch.zeros(0), torch.full((3, 3), float("nan")), torch.zeros(2, 2, dtype=torch.int64),
                       torch.zeros(1 << 10)])
