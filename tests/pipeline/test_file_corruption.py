"""Truncated and corrupt files are refused, naming the file and the problem, never misread.

Corrupt files. One small Identification is saved once and one small recording is written
once (``Recorder``); Hypothesis then truncates copies at arbitrary byte offsets, XORs arbitrary
bytes and overwrites arbitrary runs, and substitutes wrongly typed JSON values. Every damaged
copy must either be refused with the module's error (``ValueError`` for
``Identification.load``, ``RecordingError`` for ``ReplaySource``) whose message holds the
damaged file's path and says what is wrong, or load to exactly the original data. Any other
exception leaking out (``KeyError``, ``zipfile.BadZipFile``, ``TypeError``, ...) fails.

What "exactly the original" can mean follows from the two formats:

* ``.npz`` identification: every member is deflated with a zip CRC-32 and the arrays carry a
  SHA-256, so no change that decodes can alter the data; only bytes the reader ignores (e.g.
  modification times, "version made by", the local headers' copies of sizes) may change and
  then load, equal.
* recording (format v2): the images carry CRC-32s in ``frames.jsonl`` and every JSON document
  (manifest, intrinsics, each line) the CRC-32 of its canonical form, so a flipped digit inside
  a number is refused too. Only edits that leave the parsed JSON equal (e.g. whitespace in the
  manifest) may load, and then equal to the original.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import re
import shutil
import struct
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from kpservo.hardware.recording import Recorder
from kpservo.hardware.replay import RecordingError, ReplaySource
from kpservo.identify import discover_config_space, fit_input_map_report
from kpservo.pipeline.identification import Identification
from kpservo.rgbd import Intrinsics, RGBDFrame

SETTINGS = dict(
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
H, W = 24, 32
INTR = Intrinsics(50.0, 52.0, 15.5, 11.5, W, H)
NUM_FRAMES = 3


# ---- helpers ----------------------------------------------------------------------------------


def assert_refusal_names(err: BaseException, path: Path) -> None:
    """The message holds ``path`` and, besides it, words saying what is wrong."""
    msg = str(err)
    assert str(path) in msg, f"message {msg!r} does not name {path}"
    rest = msg.replace(str(path), " ")
    assert len(re.findall(r"[A-Za-z]{3,}", rest)) >= 2, f"message {msg!r} says no problem"


def edits(size: int, hot: tuple[tuple[int, int], ...] = ()) -> st.SearchStrategy:
    """Damage to a ``size``-byte file: ("xor", [(offset, mask 1..255)] × 1–3) or ("overwrite",
    offset, 1–16 arbitrary bytes; the length is kept). Offsets are uniform or, half the time,
    inside one of the ``hot`` [start, stop) ranges."""
    where = st.integers(0, size - 1)
    if hot:
        where = st.one_of(
            where, st.sampled_from(hot).flatmap(lambda r: st.integers(r[0], r[1] - 1))
        )
    xor = st.tuples(
        st.just("xor"), st.lists(st.tuples(where, st.integers(1, 255)), min_size=1, max_size=3)
    )
    overwrite = st.tuples(st.just("overwrite"), where, st.binary(min_size=1, max_size=16))
    return st.one_of(xor, overwrite)


def apply_edit(raw: bytes, edit: tuple) -> bytes:
    out = bytearray(raw)
    if edit[0] == "xor":
        for offset, mask in edit[1]:
            out[offset] ^= mask
    else:
        _, offset, data = edit
        data = data[: len(raw) - offset]
        out[offset : offset + len(data)] = data
    return bytes(out)


# ---- identification (.npz) ------------------------------------------------------------------


def _small_identification() -> Identification:
    """An Identification of a synthetic planar mechanism (two slides and a hinge at c0), built
    from exact poses: the real ConfigSpace and M fit, no rendering, 24×32 reference images."""
    rng = np.random.default_rng(7)
    T, dt = 12, 0.1
    u = rng.uniform(-0.3, 0.3, size=(T, 3))
    c0 = np.array([0.02, -0.01, 1.0])
    q = np.concatenate([np.zeros((1, 3)), np.cumsum(u * dt, axis=0)])  # (T+1, 3): x, y, θ
    c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
    R = np.zeros((T + 1, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    centre = c0 + np.stack([q[:, 0], q[:, 1], np.zeros(T + 1)], axis=1)
    t = centre - np.einsum("kij,j->ki", R, c0)  # the pivot c0 moves to centre
    space = discover_config_space(
        jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32), translation_origin="raw"
    )
    q6 = np.asarray(space.to_configs(jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32)))
    fit = fit_input_map_report(jnp.asarray(space.trim(jnp.asarray(q6))), jnp.asarray(u), dt)
    n = 20
    rgb = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.8, 1.2, size=(H, W)).astype(np.float32)
    mask = np.zeros((H, W), bool)
    mask[6:18, 8:24] = True
    return Identification(
        space=space,
        M=np.asarray(fit.M, np.float64),
        fit={"cond": float(fit.cond), "rank": int(fit.rank), "ok": bool(fit.ok)},
        dt=dt,
        reference=RGBDFrame(rgb, depth, INTR, 12.5, 0),
        body_mask=mask,
        motion_mask=mask | np.roll(mask, 3, axis=1),
        uv0=rng.uniform(8, 24, size=(n, 2)).astype(np.float32),
        P0=rng.uniform(-0.1, 0.1, size=(n, 3)).astype(np.float32),
        valid0=rng.random(n) > 0.1,
        commands=u,
        rotations=R.astype(np.float32),
        translations=t.astype(np.float32),
        pose_ok=np.ones(T + 1, bool),
        num_inliers=rng.integers(10, 20, size=T + 1),
        q=q6,
        timings={"track_s": 0.5},
    )


def identification_diff(a: Identification, b: Identification) -> list[str]:
    """Names of the fields in which two Identifications differ (arrays: dtype, shape, values)."""

    def same(x, y) -> bool:
        if not isinstance(x, np.ndarray | jnp.ndarray):
            return x == y
        x, y = np.asarray(x), np.asarray(y)
        return x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)

    pairs = {}
    for f in dataclasses.fields(a.space):
        pairs[f"space.{f.name}"] = getattr(a.space, f.name), getattr(b.space, f.name)
    for k in ("rgb", "depth", "intrinsics", "timestamp"):
        pairs[f"reference.{k}"] = getattr(a.reference, k), getattr(b.reference, k)
    for f in dataclasses.fields(a):
        if f.name not in ("space", "reference"):
            pairs[f.name] = getattr(a, f.name), getattr(b, f.name)
    return [name for name, (x, y) in pairs.items() if not same(x, y)]


def _zip_structure(raw: bytes) -> tuple[tuple[int, int], ...]:
    """[start, stop) byte ranges of the zip's own records (local headers, central directory and
    end record): where a uniform offset rarely lands in a file that is mostly deflated data."""
    with zipfile.ZipFile(io.BytesIO(raw)) as z:
        ranges = []
        for info in z.infolist():
            start = info.header_offset
            name_len, extra_len = struct.unpack("<HH", raw[start + 26 : start + 30])
            ranges.append((start, start + 30 + name_len + extra_len))
        ranges.append((z.start_dir, len(raw)))
    return tuple(ranges)


@dataclasses.dataclass(frozen=True)
class SavedIdentification:
    """The saved file's bytes, what loading it gives and the zip records' byte ranges."""

    raw: bytes = dataclasses.field(repr=False)
    loaded: Identification = dataclasses.field(repr=False)
    hot: tuple[tuple[int, int], ...]


@pytest.fixture(scope="module")
def ident_file(tmp_path_factory) -> SavedIdentification:
    path = _small_identification().save(tmp_path_factory.mktemp("ident") / "ident.npz")
    raw = path.read_bytes()
    return SavedIdentification(raw, Identification.load(path), _zip_structure(raw))


def _load_identification(raw: bytes) -> tuple[Path, Identification | ValueError]:
    """Write ``raw`` to a fresh file and load it: the Identification, or the ValueError."""
    path = Path(tempfile.mkdtemp(prefix="kpservo_corrupt_")) / "ident.npz"
    path.write_bytes(raw)
    try:
        return path, Identification.load(path)
    except ValueError as err:  # anything else leaks and fails the test
        return path, err
    finally:
        shutil.rmtree(path.parent)


def test_identification_round_trip_is_exact(ident_file):
    """The reference the corruption tests compare against: save → load loses nothing, and the
    synthetic mechanism is identified as what it is (two slides, one hinge)."""
    assert identification_diff(ident_file.loaded, _small_identification()) == []
    assert ident_file.loaded.dims == (2, 1) and ident_file.loaded.fit["ok"]


@settings(max_examples=80, **SETTINGS)
@given(data=st.data())
def test_truncated_identification_is_refused(ident_file, data):
    raw = ident_file.raw
    cut = data.draw(st.integers(0, len(raw) - 1), label="cut")
    path, out = _load_identification(raw[:cut])
    assert isinstance(out, ValueError), f"a {cut}-byte prefix of {len(raw)} loaded"
    assert_refusal_names(out, path)


@settings(max_examples=250, **SETTINGS)
@given(data=st.data())
def test_corrupt_identification_is_refused_or_identical(ident_file, data):
    raw = ident_file.raw
    bad = apply_edit(raw, data.draw(edits(len(raw), ident_file.hot), label="edit"))
    path, out = _load_identification(bad)
    if isinstance(out, ValueError):
        event("refused")
        assert_refusal_names(out, path)
    else:
        event("loaded, identical" if bad != raw else "unchanged bytes")
        assert identification_diff(out, ident_file.loaded) == []


# ---- recording (Recorder folder) ------------------------------------------------------------

TARGETS = ("manifest.json", "intrinsics.json", "frames.jsonl", "commands.jsonl",
           "rgb/000001.png", "depth/000002.png")  # fmt: skip
JSON_TARGETS = TARGETS[:4]


def _make_frame(i: int, rng: np.random.Generator) -> RGBDFrame:
    rgb = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 3.0, size=(H, W)).astype(np.float32)
    depth[0, :4] = 0.0  # a hole: stored as 0
    return RGBDFrame(rgb, depth, INTR, timestamp=10.0 + 0.1 * i, index=100 + i)


def snapshot(run: Path) -> dict[str, object]:
    """Everything a reader gets from a recording, flat: decoded images, per-frame and
    per-command records, intrinsics, manifest. Raises what ReplaySource raises."""
    src = ReplaySource(run)
    snap: dict[str, object] = {"complete": src.complete, "frames": len(src),
                               "commands": len(src.commands)}  # fmt: skip
    snap.update({f"intrinsics.{k}": v for k, v in dataclasses.asdict(src.intrinsics).items()})
    snap.update({f"manifest.{k}": v for k, v in src.manifest.items()})
    for i, rec in enumerate(src.frames_meta):
        snap.update({f"frames_meta[{i}].{k}": v for k, v in rec.items()})
        f = src.frame(i)
        for name in ("rgb", "depth"):
            a = getattr(f, name)
            snap[f"frames[{i}].{name}"] = (a.shape, a.dtype.str, hashlib.sha256(a).hexdigest())
        snap[f"frames[{i}].timestamp"], snap[f"frames[{i}].index"] = f.timestamp, f.index
    for i, rec in enumerate(src.commands):
        snap.update({f"commands[{i}].{k}": v for k, v in rec.items()})
    return snap


def snapshot_diff(a: dict, b: dict) -> set[str]:
    return {k for k in a.keys() | b.keys() if a.get(k, KeyError) != b.get(k, KeyError)}


@dataclasses.dataclass(frozen=True)
class Recorded:
    """A closed recording folder and its snapshot."""

    run: Path
    snap: dict[str, object] = dataclasses.field(repr=False)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Recorded:
    """A closed 3-frame PNG recording with 3 commands and a stop."""
    run = tmp_path_factory.mktemp("rec") / "run"
    rng = np.random.default_rng(1)
    with Recorder(run, INTR, meta={"dt_s": 0.1}, fsync=False, background=False) as rec:
        for i in range(NUM_FRAMES):
            rec.add_frame(_make_frame(i, rng))
            rec.add_command(np.array([0.1 * i, -0.2]), 0.1, timestamp=10.0 + 0.1 * i)
        rec.add_command(np.zeros(2), 0.0, timestamp=10.35, kind="stop")
    return Recorded(run, snapshot(run))


def _replay_damaged(run: Path, target: str, damage: Callable[[bytes], bytes]):
    """Copy ``run``, replace ``target``'s bytes by ``damage(bytes)`` and read the copy.

    Returns (damaged file's path, snapshot or RecordingError)."""
    tmp = Path(tempfile.mkdtemp(prefix="kpservo_corrupt_"))
    try:
        copy = shutil.copytree(run, tmp / "run")
        path = copy / target
        path.write_bytes(damage(path.read_bytes()))
        try:
            return path, snapshot(copy)
        except RecordingError as err:  # anything else leaks and fails the test
            return path, err
    finally:
        shutil.rmtree(tmp)


def test_recording_round_trip_is_exact(recording):
    """The reference the corruption tests compare against is the recorded data."""
    snap = recording.snap
    rng = np.random.default_rng(1)
    for i in range(NUM_FRAMES):
        f = _make_frame(i, rng)
        assert snap[f"frames[{i}].rgb"][2] == hashlib.sha256(f.rgb).hexdigest()
        assert snap[f"frames[{i}].timestamp"] == f.timestamp
    assert snap["complete"] is True and snap["frames"] == NUM_FRAMES and snap["commands"] == 4


@pytest.mark.parametrize("target", TARGETS)
@settings(max_examples=30, **SETTINGS)
@given(data=st.data())
def test_truncated_recording_file_is_refused(recording, target, data):
    run = recording.run
    size = (run / target).stat().st_size
    cut = data.draw(st.integers(0, size - 1), label="cut")
    path, out = _replay_damaged(run, target, lambda raw: raw[:cut])
    assert isinstance(out, RecordingError), f"{target} cut to {cut} of {size} bytes loaded"
    assert_refusal_names(out, path)


@pytest.mark.parametrize("target", TARGETS)
@settings(max_examples=80, **SETTINGS)
@given(data=st.data())
def test_corrupt_recording_file_is_refused_or_unchanged(recording, target, data):
    """Arbitrary bytes of one file XORed or overwritten. In the JSON files half of the offsets
    hit a digit (a digit flipped anywhere, a count, an index, a timestamp or a command value,
    must be refused: the per-document crc32 covers them)."""
    run, original = recording.run, recording.snap
    raw = (run / target).read_bytes()
    digits = tuple((m.start(), m.end()) for m in re.finditer(rb"[0-9]+", raw))
    hot = digits if target in JSON_TARGETS else ()
    bad = apply_edit(raw, data.draw(edits(len(raw), hot), label="edit"))
    path, out = _replay_damaged(run, target, lambda _: bad)
    if isinstance(out, RecordingError):
        event("refused")
        assert_refusal_names(out, path)
        return
    changed = snapshot_diff(out, original)
    assert not changed, f"silently changed: {sorted(changed)}"
    event("unchanged bytes" if bad == raw else "loaded, identical")


def _json_values(draw_type: str):
    """JSON values of any type but ``draw_type`` (bool, number, string, list, dict, null)."""
    by_type = {
        "bool": st.booleans(),
        "number": st.one_of(st.integers(-5, 5), st.floats(-1e3, 1e3)),
        "string": st.text(max_size=6),
        "list": st.lists(st.integers(-2, 2), max_size=3),
        "dict": st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
        "null": st.none(),
    }
    return st.one_of(*(s for k, s in by_type.items() if k != draw_type))


def _json_type(v) -> str:
    if isinstance(v, bool):
        return "bool"
    if isinstance(v, int | float):
        return "number"
    return {str: "string", list: "list", dict: "dict", type(None): "null"}[type(v)]


@pytest.mark.parametrize("target", JSON_TARGETS)
@settings(max_examples=40, **SETTINGS)
@given(data=st.data())
def test_wrongly_typed_json_field_is_refused(recording, target, data):
    """One field of one record (the manifest, intrinsics, a frame or command line) replaced by
    a value of another JSON type: always refused, never read as something else."""
    run = recording.run
    text = (run / target).read_text()
    jsonl = target.endswith(".jsonl")
    records = [json.loads(x) for x in text.splitlines()] if jsonl else [json.loads(text)]
    n = data.draw(st.integers(0, len(records) - 1), label="record")
    key = data.draw(st.sampled_from(sorted(records[n])), label="key")
    value = data.draw(_json_values(_json_type(records[n][key])), label="value")
    records[n][key] = value
    text = "".join(json.dumps(r) + "\n" for r in records) if jsonl else json.dumps(records[0])
    path, out = _replay_damaged(run, target, lambda _: text.encode())
    assert isinstance(out, RecordingError), f"{target}: {key}={value!r} loaded"
    assert_refusal_names(out, path)


def test_digit_flip_in_a_timestamp_is_refused(recording):
    run, original = recording.run, recording.snap
    assert original["frames[1].timestamp"] == pytest.approx(10.1)

    def flip(raw: bytes) -> bytes:  # frame 1's timestamp 10.1 -> 20.1 (one bit: '1' ^ '2' = 3)
        lines = raw.split(b"\n")
        lines[1], hits = re.subn(rb'("timestamp": )1', rb"\g<1>2", lines[1], count=1)
        if hits != 1:
            raise RuntimeError(f"no timestamp in {lines[1]!r}")  # not an xfail: the setup broke
        return b"\n".join(lines)

    path, out = _replay_damaged(run, "frames.jsonl", flip)
    assert isinstance(out, RecordingError), (
        f"frames[1].timestamp read as {out['frames[1].timestamp']}"
    )
