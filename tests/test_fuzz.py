"""Fuzz suite: every input surface ends in a clear error (its declared type) or a valid result, never another
exception, and within bounded time.

Surfaces: track, drone and TrainConfig mappings and YAML text, ``.qpol`` policy files (manifest fields and raw
bytes), MAVLink bytes at the decoder (then the offboard client's handler), and mocap frames at the filter.

A seeded generator, not hypothesis: case ``i`` of surface ``s`` draws from ``default_rng([QUADRACE_FUZZ_SEED, s,
i])``, so a failure names the case and reruns alone (``QUADRACE_FUZZ_FIRST=i QUADRACE_FUZZ_CASES=1``), and the
budget is a plain case count: ``QUADRACE_FUZZ_CASES`` per surface (a small default for CI; ``make fuzz`` runs
100,000). Inputs are valid shipped files with 1-4 random mutations (a field replaced by an edge value, scaled,
dropped, duplicated, nested; bytes flipped, cut, inserted), so most cases get past the first check.
"""

from __future__ import annotations

import copy
import math
import os
import time
import traceback
from pathlib import Path

import numpy as np
import pytest

from quadrace import ConfigError

CASES = int(os.environ.get("QUADRACE_FUZZ_CASES", "100"))
FIRST = int(os.environ.get("QUADRACE_FUZZ_FIRST", "0"))
SEED = int(os.environ.get("QUADRACE_FUZZ_SEED", "0"))
MAX_CASE_S = 5.0  # CPU s (not wall time: a busy machine does not make a hang): a slower case is reported
ROOT = Path(__file__).resolve().parents[1]

# values that broke parsers before: sizes, signs, tiny and huge magnitudes, non-finite floats, wrong types
EDGE = [None, True, False, 0, -1, 1, 3, 2**31, -2**63, 2**64, 10**60, -10**60, 0.0, -0.0, 1e-300, 1e-9, 0.5, 1e9,
        1e300, -1e300, math.nan, math.inf, -math.inf, "", "x", "1e3", "nan", "../../x", "\x00", "\u202e", [], {},
        [0], [1, 2], [math.nan] * 3, {"a": 1}, [[[]]]]
YAML_CHARS = list("[]{}:,-&*!|>'\"#%@`?\n \t0123456789.eE+_") + ["\u00e9", "\ufeff", "\x00", "~", "null", "1e999"]


def _edge(rng) -> object:
    k = rng.integers(4)
    if k == 0:
        return float(rng.choice([-1, 1]) * 10.0 ** rng.uniform(-320, 308))
    if k == 1:
        return int(rng.integers(-2**62, 2**62)) * int(rng.choice([1, 10**int(rng.integers(0, 60))]))
    return copy.deepcopy(EDGE[int(rng.integers(len(EDGE)))])


def _nodes(data) -> list[tuple[object, object]]:
    """(container, key) of every node below the root, iteratively."""
    out, stack = [], [data]
    while stack:
        node = stack.pop()
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for k, v in items:
            out.append((node, k))
            stack.append(v)
    return out


def mutate(rng, data):
    """A deep copy of a JSON-like ``data`` with 1-4 random structural or value mutations."""
    data = copy.deepcopy(data)
    for _ in range(int(rng.integers(1, 5))):
        nodes = _nodes(data)
        if not nodes or rng.random() < 0.02:
            return _edge(rng)  # the whole document replaced
        parent, key = nodes[int(rng.integers(len(nodes)))]
        value, op = parent[key], int(rng.integers(8))
        if op <= 2:
            parent[key] = _edge(rng)
        elif op == 3 and isinstance(value, (int, float)) and not isinstance(value, bool):
            parent[key] = value * float(rng.choice([-1.0, 1e-12, 1e-3, 0.5, 2.0, 1e3, 1e12]))
        elif op == 4:
            del parent[key]
        elif op == 5:
            if isinstance(parent, dict):
                parent[str(rng.choice(["extra", "size", "pos", "mass", "gates", "hidden"]))] = copy.deepcopy(value)
            else:
                parent.extend(copy.deepcopy([value] * int(rng.integers(1, 4))))
        elif op == 6:
            depth = int(rng.integers(1, 100))
            for _ in range(depth):
                value = [value]
            parent[key] = value
        elif isinstance(value, (list, str)):
            parent[key] = value[: int(rng.integers(len(value) + 1))]
        else:
            parent[key] = str(value)
    return data


def mutate_text(rng, text: str) -> str:
    for _ in range(int(rng.integers(1, 5))):
        i, j = sorted(int(x) for x in rng.integers(0, len(text) + 1, 2))
        op = int(rng.integers(5))
        if op == 0:
            text = text[:i] + text[j:]
        elif op == 1:
            text = text[:i] + text[i:j] * int(rng.integers(2, 5)) + text[i:]
        elif op == 2:
            text = text[:i] + "".join(rng.choice(YAML_CHARS, int(rng.integers(1, 8)))) + text[i:]
        elif op == 3:
            n = int(rng.integers(1, 600))  # PyYAML's recursion ends at a few hundred levels
            text = text[:i] + "[" * n + "]" * int(rng.integers(0, n + 1)) + text[i:]
        else:
            text = text[:i] + str(rng.choice(["9" * 61, "-1e-300", ".nan", ".inf", "0x1F", "1_0", "0o7"])) + text[j:]
    return text


def mutate_bytes(rng, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 5))):
        op = int(rng.integers(5))
        if not b:
            op = 2
        if op == 0:
            b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
        elif op == 1:
            b[int(rng.integers(len(b)))] = int(rng.integers(256))
        elif op == 2:
            i = int(rng.integers(len(b) + 1))
            b[i:i] = rng.integers(0, 256, int(rng.integers(1, 40))).astype(np.uint8).tobytes()
        elif op == 3:
            i = int(rng.integers(len(b)))
            del b[i:i + int(rng.integers(1, 64))]
        else:
            b = b[: int(rng.integers(len(b) + 1))]
    return bytes(b)


def run_surface(surface: int, case, declared: tuple[type[BaseException], ...] = ()) -> None:
    """``case(rng)`` for CASES seeded cases: raising one of ``declared`` is a clear refusal; any other exception
    (an assertion on a valid result included) or a case over MAX_CASE_S is a failure, listed with its index."""
    failures, refused = [], 0
    for i in range(FIRST, FIRST + CASES):
        rng = np.random.default_rng([SEED, surface, i])
        t0 = time.process_time()
        try:
            case(rng)
        except declared as exc:
            refused += 1
            assert str(exc).strip(), f"case {i}: an empty error message"
        except Exception as exc:  # noqa: BLE001 - exactly what the suite looks for
            failures.append(f"case {i}: {type(exc).__name__}: {str(exc)[:200]}\n"
                            + "".join(traceback.format_exception(exc)[-3:]))
        dt = time.process_time() - t0
        if dt > MAX_CASE_S:
            failures.append(f"case {i}: took {dt:.1f} CPU s (a hang?)")
    assert not failures, (f"{len(failures)} of {CASES} cases escaped (rerun one: QUADRACE_FUZZ_SEED={SEED} "
                          f"QUADRACE_FUZZ_FIRST=<case> QUADRACE_FUZZ_CASES=1):\n" + "\n".join(failures[:5]))
    valid = CASES - refused - len(failures)
    print(f"surface {surface}: {CASES} cases, {refused} refused, {valid} valid")
    # the mutations reach the checks, and leave some inputs valid (so the valid-result assertions run too)
    assert not declared or CASES < 20 or (refused > 0 and valid > 0)


# ---------------------------------------------------------------- tracks, drones, configs
def _yaml_sources(folder: Path) -> list[str]:
    return [p.read_text() for p in sorted(folder.glob("*.yaml"))]


def test_fuzz_track_mappings_and_yaml():
    from quadrace.track import (
        MAX_TIME_LIMIT,
        MIN_GATE_SIZE,
        MIN_TIME_LIMIT,
        TRACKS_DIR,
        track_from_dict,
        track_to_dict,
    )
    from quadrace.yaml_files import loads

    texts = _yaml_sources(TRACKS_DIR)
    dicts = [loads(t) for t in texts] + [track_to_dict(track_from_dict(loads(t))) for t in texts]

    def case(rng):
        if rng.random() < 0.3:
            data = loads(mutate_text(rng, texts[int(rng.integers(len(texts)))]), "fuzz.yaml")
        else:
            data = mutate(rng, dicts[int(rng.integers(len(dicts)))])
        t = track_from_dict(data, "fuzz.yaml")
        assert t.box_min[2] >= 0 and MIN_TIME_LIMIT <= t.time_limit <= MAX_TIME_LIMIT
        assert np.all(t.gate_size >= MIN_GATE_SIZE) and np.all(np.isfinite(t.gate_rot))
        assert np.all(t.start_pos > t.box_min) and np.all(t.start_pos < t.box_max)

    run_surface(0, case, (ConfigError,))


def test_fuzz_drone_mappings_and_yaml():
    from quadrace import ASSETS_DIR
    from quadrace.drone import MAX_THRUST_TO_WEIGHT, drone_from_dict
    from quadrace.yaml_files import loads

    texts = _yaml_sources(ASSETS_DIR / "drones")
    dicts = [loads(t) for t in texts] + [drone_from_dict(loads(t)).to_dict() for t in texts]

    def case(rng):
        if rng.random() < 0.3:
            data = loads(mutate_text(rng, texts[int(rng.integers(len(texts)))]), "fuzz.yaml")
        else:
            data = mutate(rng, dicts[int(rng.integers(len(dicts)))])
        d = drone_from_dict(data, "fuzz.yaml")
        assert 1.0 < d.accel_max / d.gravity <= MAX_THRUST_TO_WEIGHT and np.isfinite(d.omega_max)
        assert np.all(np.isfinite(d.allocation_inv))

    run_surface(1, case, (ConfigError,))


def test_fuzz_train_config_mappings_and_yaml():
    from acmpc.config import TrainConfig
    from quadrace.yaml_files import loads

    texts = [p.read_text() for p in sorted((ROOT / "configs").rglob("*.yaml"))]
    dicts = [loads(t) or {} for t in texts]
    assert all(TrainConfig.from_dict(d) for d in dicts)  # the base cases are valid (and the imports are done)

    def case(rng):
        if rng.random() < 0.3:
            data = loads(mutate_text(rng, texts[int(rng.integers(len(texts)))]), "fuzz.yaml")
        else:
            data = mutate(rng, dicts[int(rng.integers(len(dicts)))])
        cfg = TrainConfig.from_dict(data, "fuzz.yaml")
        assert cfg.validate() is cfg

    run_surface(2, case, (ConfigError,))


# ---------------------------------------------------------------- .qpol policy files
def _small_policy():
    """The shipped AC-MLP policy's manifest with an [8, 8] network and random weights: a valid, sealed policy
    that loads in milliseconds (the shipped 256-wide one takes ~100x longer)."""
    from hil.policy_file import read_policy_file

    manifest, _ = read_policy_file(ROOT / "assets" / "policies" / "circle_acmlp_transfer.qpol")
    manifest = {k: v for k, v in manifest.items() if k != "sha256"}
    manifest["network"]["hidden"] = [8, 8]
    rng = np.random.default_rng(0)
    shapes = {"net.0.weight": (8, 36), "net.0.bias": (8,), "net.2.weight": (8, 8), "net.2.bias": (8,),
              "net.4.weight": (4, 8), "net.4.bias": (4,)}
    return manifest, {k: (0.1 * rng.normal(size=s)).astype(np.float32) for k, s in shapes.items()}


def _write_unchecked(path: Path, manifest, weights) -> None:
    """A policy file as an attacker writes it: sealed when the manifest can be (so the checks behind the seal
    are reached), any JSON (NaN included) and any array otherwise."""
    import io
    import json
    import zipfile

    from hil.policy_file import MANIFEST_NAME, SCHEMA_VERSION, WEIGHTS_DIR, seal

    manifest = {**manifest, "schema": SCHEMA_VERSION} if isinstance(manifest, dict) else manifest
    if isinstance(manifest, dict):
        try:
            manifest["sha256"] = seal(manifest, weights)
        except (ValueError, TypeError):
            manifest["sha256"] = "0" * 64
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(MANIFEST_NAME, json.dumps(manifest, default=str))
        for name, a in weights.items():
            buf = io.BytesIO()
            np.save(buf, a, allow_pickle=False)
            zf.writestr(f"{WEIGHTS_DIR}{name}.npy", buf.getvalue())


def test_fuzz_policy_files(tmp_path):
    from hil.export import load_policy

    manifest, weights = _small_policy()
    good = tmp_path / "good.qpol"
    _write_unchecked(good, manifest, weights)
    assert load_policy(good).obs_dim == 36  # the base case is valid
    good_bytes = good.read_bytes()
    path = tmp_path / "fuzz.qpol"

    def case(rng):
        k = rng.random()
        if k < 0.25:
            path.write_bytes(mutate_bytes(rng, good_bytes))
        else:
            w = dict(weights)
            if k > 0.85:  # an array changed: values, shape or dtype
                name = sorted(w)[int(rng.integers(len(w)))]
                a = w[name].astype(rng.choice([np.float32, np.float64, np.float16, np.int32]))
                a = a.reshape(-1) if rng.random() < 0.3 else a
                if rng.random() < 0.5 and a.dtype.kind == "f":
                    a = a.copy()
                    a.flat[int(rng.integers(a.size))] = rng.choice([np.nan, np.inf, 1e30])
                w[name] = a
            _write_unchecked(path, mutate(rng, manifest) if k <= 0.85 or rng.random() < 0.3 else manifest, w)
        pol = load_policy(path)
        x0 = np.zeros(pol.nx)
        x0[3] = 1.0
        assert np.all(np.isfinite(pol.step(np.zeros(pol.obs_dim), x0).action))

    run_surface(3, case, (ConfigError,))


# ---------------------------------------------------------------- MAVLink bytes
def _field_value(rng, ftype: str) -> object:
    if ftype in ("float", "double"):
        return float(rng.choice([rng.normal() * 10 ** rng.uniform(-3, 30), np.nan, np.inf, -np.inf, 0.0]))
    bits = int("".join(c for c in ftype if c.isdigit()))
    if bits == 64:
        return int(rng.integers(0, 2**62))
    lo, hi = (0, 2**bits) if ftype.startswith("uint") else (-2**(bits - 1), 2**(bits - 1))
    return int(rng.integers(lo, hi, dtype=np.int64))


def _random_message(rng, mav):
    """A message of a random type of the dialect, every field random (NaN / inf floats, any integer in range)."""
    ids = sorted(mav.mavlink_map)
    cls = mav.mavlink_map[ids[int(rng.integers(len(ids)))]]
    args = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):  # the constructor's order
        n = cls.array_lengths[cls.ordered_fieldnames.index(name)]  # lengths are in wire order
        if ftype == "char":
            args.append(rng.integers(0, 256, int(rng.integers(0, max(n, 1) + 1))).astype(np.uint8).tobytes())
        else:
            args.append([_field_value(rng, ftype) for _ in range(n)] if n else _field_value(rng, ftype))
    return cls(*args)


def test_fuzz_mavlink_bytes_at_the_decoder_and_the_offboard_handler():
    from struct import error as struct_error

    from hil import px4_msgs
    from hil.mavlink_codec import MAX_FRAME, MavCodec, mavlink2
    from hil.offboard import Offboard

    tx = MavCodec(1, 1)
    good = tx.encode(px4_msgs.gcs_heartbeat())
    assert [m.get_msgbuf() for m in MavCodec(255, 190).decode(good)] == [good]

    class NullLink:
        url = "null"

        def send(self, msg) -> None:
            pass

        def poll(self, timeout=0.0):
            return []

    def case(rng):
        frames = []
        for _ in range(int(rng.integers(1, 5))):
            try:
                frames.append(tx.encode(_random_message(rng, mavlink2)))
            except (OverflowError, ValueError, TypeError, struct_error):  # not encodable: never on the wire
                frames.append(good)
        data = mutate_bytes(rng, b"".join(frames)) if rng.random() < 0.8 else b"".join(frames)
        rx = MavCodec(255, 190)
        cuts = sorted(int(c) for c in rng.integers(0, len(data) + 1, int(rng.integers(0, 4))))
        msgs = []
        for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True):
            msgs += rx.decode(data[a:b])
            assert len(rx._buf) <= MAX_FRAME  # never more than one incomplete frame is kept
        off = Offboard(NullLink())
        for m in msgs:
            assert isinstance(m, mavlink2.MAVLink_message)
            off._handle(m)
        rx.reset()  # a new datagram: the codec recovers at once
        assert [m.get_msgbuf() for m in rx.decode(good)] == [good]

    run_surface(4, case)


# ---------------------------------------------------------------- mocap frames
def test_fuzz_mocap_frames_at_the_filter():
    from hil.mocap import MocapConfig, MocapFilter

    def bad_array(rng, n):
        k = int(rng.integers(6))
        if k == 0:
            return np.full(n, rng.choice([np.nan, np.inf, -np.inf]))
        if k == 1:
            return rng.normal(size=int(rng.integers(0, 8))) * 10.0 ** rng.uniform(-300, 300)
        if k == 2:
            return np.zeros((int(rng.integers(0, 3)), n))
        a = rng.normal(size=n) * 10.0 ** rng.uniform(-300, 300)
        a[int(rng.integers(n))] = rng.choice([np.nan, 1e308, -1e308, 0.0])
        return a

    assert MocapFilter(MocapConfig(url="vicon://fuzz")).estimate(0.0) is None  # filterpy imported before timing

    def case(rng):
        f = MocapFilter(MocapConfig(url="vicon://fuzz"))
        t, p, fed = 0.0, np.array([0.0, 0.0, 1.0]), 0
        for _ in range(int(rng.integers(5, 40))):
            t += float(rng.choice([0.01, 0.0, -0.01, 1e-9, 5.0])) if rng.random() < 0.2 else 0.01
            p = p + rng.normal(size=3) * 0.05
            q = np.array([1.0, 0, 0, 0]) + rng.normal(size=4) * 0.01
            tt, pp, qq = t, p.copy(), q
            r = rng.random()
            if r < 0.1:
                tt = float(rng.choice([np.nan, np.inf, -np.inf, 1e300, -1e300]))
            elif r < 0.25:
                pp = bad_array(rng, 3)
            elif r < 0.35:
                qq = bad_array(rng, 4)
            elif r < 0.45:
                pp = p + rng.normal(size=3) * float(rng.choice([1.0, 10.0, 1e6]))  # a jump
            with np.errstate(over="raise", invalid="raise"):  # no overflow / NaN inside the filter either
                ok = f.update(tt, pp, qq)
            fed += 1
            assert isinstance(ok, bool)
            est = f.estimate(t + float(rng.uniform(0, 0.1)))
            if est is not None:
                assert all(np.all(np.isfinite(x)) for x in (est.p, est.q, est.v)), est
        assert f.accepted + sum(f.rejected.values()) == fed

    run_surface(5, case)


@pytest.mark.parametrize("text", ["gates: " + "[" * 500, "a: " + "{a: " * 500, "a:\n" + "".join(
    " " * i + f"k{i}:\n" for i in range(500))])
def test_deep_yaml_found_by_the_fuzzer_is_a_config_error(text):
    """The fuzzer's first find: PyYAML's recursion on deep nesting escaped as a RecursionError."""
    from quadrace.yaml_files import loads

    with pytest.raises(ConfigError, match="malformed YAML"):
        loads(text, "fuzz.yaml")
