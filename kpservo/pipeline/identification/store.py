"""What the identification stage learned (``Identification``) and its one-file persistence.

A versioned ``.npz``: the arrays, and a JSON header holding the fit, the timings, the camera and
a SHA-256 of every array, so that a truncated, corrupt or edited file is refused on load.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from kpservo.identify import ConfigSpace
from kpservo.rgbd import Intrinsics, RGBDFrame

FORMAT = "kpservo.identification"
VERSION = 1


@dataclasses.dataclass
class Identification:
    """What the identification stage learned, and what the servo stage needs of it.

    Attributes:
        space: ConfigSpace (fixed-shape; ``space.d_t``, ``space.d_r`` for people).
        M: (d, m) input map q̇ = M u over the active configuration entries.
        fit: diagnostics of the M fit (cond, residual_rms, rank, ok as Python values).
        dt: control interval, seconds.
        reference: I_0 (rgb, depth, intrinsics) the poses are relative to.
        body_mask: (H, W) bool, the body's interior in I_0: its silhouette eroded by
            ``edge_margin_px`` (re-identification detects I_0 features only there, so that no
            matched keypoint sits on the outline, where depth mixes body and background).
        motion_mask: (H, W) bool, everywhere the body went during the excitation.
        uv0: (N, 2) the moving keypoints in I_0. P0: (N, 3) their 3-D positions, valid0 (N,).
        commands: (T, m) the excitation. rotations (T+1, 3, 3), translations (T+1, 3),
            pose_ok (T+1,), num_inliers (T+1,), q (T+1, 6): per-frame estimates.
        timings: seconds per sub-stage.
    """

    space: ConfigSpace
    M: np.ndarray
    fit: dict
    dt: float
    reference: RGBDFrame
    body_mask: np.ndarray
    motion_mask: np.ndarray
    uv0: np.ndarray
    P0: np.ndarray
    valid0: np.ndarray
    commands: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    pose_ok: np.ndarray
    num_inliers: np.ndarray
    q: np.ndarray
    timings: dict = dataclasses.field(default_factory=dict)

    @property
    def dims(self) -> tuple[int, int]:
        return self.space.d_t, self.space.d_r

    # ---- persistence --------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write one versioned ``.npz`` (arrays + a JSON header with a content checksum)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        arrays = _to_arrays(self)
        header = {
            "format": FORMAT,
            "version": VERSION,
            "fit": self.fit,
            "dt": self.dt,
            "timings": self.timings,
            "translation_origin": self.space.translation_origin,
            "intrinsics": dataclasses.asdict(self.reference.intrinsics),
            "reference_timestamp": self.reference.timestamp,
            "checksum": _checksum(arrays),
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, __header__=np.array(json.dumps(header)), **arrays)
        tmp.replace(path)
        return path

    @staticmethod
    def load(path: str | Path) -> Identification:
        """Read a file written by ``save``; a wrong, truncated or corrupt file is a clear error."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"identification file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as exc:  # zipfile.BadZipFile, EOFError, ValueError, OSError
            raise ValueError(f"{path}: not a readable identification file ({exc})") from exc
        if "__header__" not in data:
            raise ValueError(f"{path}: no kpservo header (not an identification file)")
        try:
            header = json.loads(str(data.pop("__header__")))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: corrupt header ({exc})") from exc
        if header.get("format") != FORMAT:
            raise ValueError(f"{path}: format {header.get('format')!r}, expected {FORMAT!r}")
        if header.get("version") != VERSION:
            raise ValueError(
                f"{path}: version {header.get('version')} not supported "
                f"(this build reads {VERSION})"
            )
        if header.get("checksum") != _checksum(data):
            raise ValueError(f"{path}: checksum mismatch (file corrupt or edited)")
        return _from_arrays(data, header)


_SPACE_FIELDS = [f.name for f in dataclasses.fields(ConfigSpace) if f.name != "translation_origin"]
_ARRAY_FIELDS = (
    "M", "body_mask", "motion_mask", "uv0", "P0", "valid0", "commands", "rotations",
    "translations", "pose_ok", "num_inliers", "q",
)  # fmt: skip


def _to_arrays(ident: Identification) -> dict[str, np.ndarray]:
    out = {f"space.{k}": np.asarray(getattr(ident.space, k)) for k in _SPACE_FIELDS}
    out.update({k: np.asarray(getattr(ident, k)) for k in _ARRAY_FIELDS})
    out["reference.rgb"] = ident.reference.rgb
    out["reference.depth"] = ident.reference.depth
    return out


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _from_arrays(data: dict[str, np.ndarray], header: dict) -> Identification:
    missing = [f"space.{k}" for k in _SPACE_FIELDS if f"space.{k}" not in data]
    missing += [k for k in _ARRAY_FIELDS + ("reference.rgb", "reference.depth") if k not in data]
    if missing:
        raise ValueError(f"identification file lacks {missing}")
    space = ConfigSpace(
        **{k: jnp.asarray(data[f"space.{k}"]) for k in _SPACE_FIELDS},
        translation_origin=header["translation_origin"],
    )
    intr = Intrinsics(**header["intrinsics"])
    ref = RGBDFrame(
        data["reference.rgb"], data["reference.depth"], intr, header["reference_timestamp"], 0
    )
    kw = {k: data[k] for k in _ARRAY_FIELDS}
    return Identification(
        space=space,
        fit=header["fit"],
        dt=header["dt"],
        reference=ref,
        timings=header["timings"],
        **kw,
    )
