"""A streaming PyTorch loader for TF++-layout datasets (`tfpp.md` §7) that yields exactly the samples the node's
own preprocessing makes of them (`src/samples.rs`, dumped by `endfuser samples`), so that the trainer trains on what
the node will see.

Frames: every geometric quantity is in the CARLA ego frame the files store (x forward, y right, z up from the
ground, metres); yaw is clockwise-positive. The LiDAR histogram and the BEV labels share TF++'s orientation (row ↔ y,
row 0 = 32 m to the left; column ↔ x, column 0 = 32 m behind).

What mirrors what on the Rust side:
- `find_routes`, `sample_range`, `sample_indices`, `frame_labels`, `waypoint_labels`, `into_shifted_frame`: the
  functions of the same names in `src/dataset/reader.rs`;
- `split_routes`: the split of the Rust trainer that made `weights/lite.safetensors` (every 10th route held out,
  the frame stride on the training routes only);
- `resize_image`: `ImagePreprocessor::to_tensor` (libtorch's antialiased bilinear resize on float 0..255), rounded
  to u8 as the sample set stores it;
- `lidar_histogram`: the sample set's trip of the ego-frame points through the node's `LidarPreprocessor` (into the
  LiDAR's REP-103 frame, 2.5 m down, and back: the same float32 arithmetic, so the same bins);
- `camera_visible` / `bev_targets`: `src/dataset/mod.rs` `camera_visible`, and TF++'s ignore index outside it;
- `TfppDataset`: one row of the sample set per item, in the sample set's order (plain frames of every route in sorted route
  order, then, with `twins`, every frame's camera-shift twin in the same order).

Bit for bit, not just close: three Rust-side details would otherwise leave float or grey-level differences, and
each is reproduced here. The measurements' numbers are parsed as the Rust build's serde_json parses them (with
`float_roundtrip`: correctly rounded, as Python's `float`); the ego-matrix inverse and products follow nalgebra's operation order; and the camera JPEGs are decoded as zune-jpeg
(the `image` crate's decoder) decodes them, whose integer IDCT differs from libjpeg-turbo's (PIL) by a grey level or
a few on about 0.2 % of the values (`read_rgb`: "exact", needs `jpeglib`, or "pil").

Only the measurements (small gzip JSON) are read up front, to index the samples and compute their labels; each item
reads its own jpg / laz / png, so the dataset streams from disk and pickles cheaply into DataLoader workers (it
holds no open files).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gzip
import json
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from .model import command_one_hot

# ---------------------------------------------------------------- constants (src/dataset/mod.rs, lidar.rs)
SKIP_FIRST = 10  # TF++'s loader skips the first 10 saved frames
PRED_LEN = 8  # future waypoints per label: one saved frame (4 Hz) each
ROLLOUT_LABELS = "expert_rollout"  # results.json.gz meta.labels of DAgger routes (expert-rollout waypoint labels)

BEV_SIDE = 256
BEV_PIXELS_PER_METER = 4.0
BEV_CLASSES = 11
BEV_HALF_M = BEV_SIDE / 2.0 / BEV_PIXELS_PER_METER
CAMERA_FOV_DEG = 110.0
CAMERA_POS_X = -1.5  # the camera sits 1.5 m behind the ego origin
IGNORE = -100  # cross-entropy ignore index for BEV pixels the camera does not see

# The LiDAR BEV histogram (BevConfig / Extrinsics defaults): ±32 m at 4 px/m, only points strictly above 0.2 m and
# below 100 m count, counts clipped at 5 and divided by 5; the sensor is mounted 2.5 m above the ego origin.
LIDAR_HALF_EXTENT_M = np.float32(32.0)
LIDAR_PIXELS_PER_METER = np.float32(4.0)
LIDAR_SPLIT_HEIGHT_M = np.float32(0.2)
LIDAR_MAX_HEIGHT_M = np.float32(100.0)
LIDAR_MAX_HITS = 5.0
LIDAR_MOUNT_Z_M = np.float32(2.5)
LIDAR_SIDE = 256


# ---------------------------------------------------------------- small readers
_U64_MAX = 2**64 - 1


def _serde_int(s: str):
    """A JSON integer token as serde_json reads it: an int while it fits u64 (i64 when negative; `-0` is −0.0), else
    the correctly rounded float (the Rust build has serde_json's `float_roundtrip`, as Python's `float` rounds)."""
    v = int(s)
    if s.startswith("-"):
        return -0.0 if v == 0 else (v if v >= -(2**63) else float(s))
    return v if v <= _U64_MAX else float(s)


def read_gz_json(path: Path):
    """A gzip-compressed JSON file (measurements, results), its numbers parsed as the Rust reader's serde_json
    parses them: floats correctly rounded, integers by `_serde_int`."""
    with gzip.open(path, "rt", encoding="utf-8") as f:
        return json.load(f, parse_float=float, parse_int=_serde_int)


def _num(v) -> Optional[float]:
    """serde_json's `as_f64`: a JSON number (not a bool) as float, else None."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v)


def _get(v, *keys):
    """serde_json's `v[k1][k2]...` indexing: None where a key or index is missing or the value is not a container."""
    for k in keys:
        if isinstance(k, str):
            v = v.get(k) if isinstance(v, dict) else None
        else:
            v = v[k] if isinstance(v, list) and 0 <= k < len(v) else None
    return v


# ---------------------------------------------------------------- routes
@dataclass(frozen=True)
class Route:
    """A route folder (`rgb/`, `lidar/`, `measurements/`, `results.json.gz`) with its saved-frame count.

    `stride`: keep every `stride`-th sample of the route (1 = all), as the Rust trainer does for its training
    routes (consecutive frames are near copies); the labels still come from every saved frame."""

    dir: Path
    frames: int
    stride: int = 1


def _path_key(p: Path):
    """Rust's `PathBuf` order: component by component (so `a/b` sorts before `a-b`), bytes within a component."""
    return tuple(os.fsencode(c) for c in Path(p).parts)


def find_routes(roots: Sequence[os.PathLike], all: bool = False) -> list[Route]:
    """Every route folder (a folder with `measurements/`) under `roots`, sorted by path, that TF++ would train on:
    `results.json.gz` with `scores.score_composed` == 100, or labelled by expert rollouts (`meta.labels` ==
    "expert_rollout", DAgger data) whatever its score; every route folder when `all`. A route folder is not searched
    further; roots that do not exist are skipped."""
    out = []
    stack = [Path(r) for r in roots]
    while stack:
        d = stack.pop()
        if (d / "measurements").is_dir():
            res = d / "results.json.gz"
            r = read_gz_json(res) if res.exists() else None
            score = _num(_get(r, "scores", "score_composed"))
            perfect = score is not None and score >= 100.0 - 1e-9
            expert_labelled = _get(r, "meta", "labels") == ROLLOUT_LABELS
            if perfect or expert_labelled or all:
                frames = sum(1 for e in os.scandir(d / "measurements") if e.name.endswith(".json.gz"))
                out.append(Route(d, frames))
            continue
        if d.is_dir():
            stack.extend(Path(e.path) for e in os.scandir(d))
    out.sort(key=lambda r: _path_key(r.dir))
    return out


def split_routes(data: Sequence[os.PathLike], val_data: Sequence[os.PathLike] = (), *, all_routes: bool = False,
                 frame_stride: int = 1, val_every_nth_route: int = 10) -> tuple[list[Route], list[Route]]:
    """(training, validation) routes as the Rust trainer splits them: the routes of `val_data` (all of them,
    whatever their score) for validation when given, else every `val_every_nth_route`-th route of `data` in sorted
    order (route i with i % n == n − 1, n clamped to 2..=len). The training routes get `frame_stride`, the
    validation routes keep every sample."""
    routes = find_routes(data, all_routes)
    if not val_data:
        nth = min(max(val_every_nth_route, 2), max(len(routes), 2))
        val = [r for i, r in enumerate(routes) if i % nth == nth - 1]
        routes = [r for i, r in enumerate(routes) if i % nth != nth - 1]
    else:
        val = find_routes(val_data, True)
    routes = [replace(r, stride=frame_stride) for r in routes]
    if not routes:
        raise ValueError(f"no training routes under {[str(d) for d in data]} (TF++ uses only routes with results.json.gz "
                         "score_composed == 100; all_routes=True to relax)")
    return routes, val


def read_measurements(route: Route) -> list:
    """Every frame's `measurements/%04d.json.gz` of a route (labels need the frames after each sample too)."""
    return [read_gz_json(route.dir / "measurements" / f"{i:04d}.json.gz") for i in range(route.frames)]


# ---------------------------------------------------------------- samples and labels
def sample_range(frames: int) -> range:
    """Candidate sample indices of a route: [SKIP_FIRST, N − PRED_LEN − 1)."""
    return range(SKIP_FIRST, max(frames - (PRED_LEN + 1), 0, SKIP_FIRST))


def sample_indices(ms: list) -> list[int]:
    """The samples trained on: `sample_range`, less those whose label window (the intervals after frames
    i..i+PRED_LEN) holds a disturbed control (`expert_perturbed` true, recovery data), so that every label is the
    expert's own driving. A frame with its own expert rollout label (`expert_waypoints`, DAgger) is kept when that
    rollout was clean (not null), whoever drove after it."""
    def disturbed(k):
        return _get(ms[k], "expert_perturbed") is True

    out = []
    for i in sample_range(len(ms)):
        m = ms[i]
        if isinstance(m, dict) and "expert_waypoints" in m:
            keep = m["expert_waypoints"] is not None
        else:
            keep = not any(disturbed(k) for k in range(i, i + PRED_LEN))
        if keep:
            out.append(i)
    return out


def _ego_matrix(m, where: str) -> list:
    """A frame's `ego_matrix` as 4 rows of 4 floats: zeros where a row or entry is missing, NaN where an entry is
    not a number (the Rust reader's reading)."""
    rows = _get(m, "ego_matrix")
    if not isinstance(rows, list):
        raise ValueError(f"{where}: no ego_matrix")
    out = [[0.0] * 4 for _ in range(4)]
    for r, row in enumerate(rows[:4]):
        if isinstance(row, list):
            for c, v in enumerate(row[:4]):
                x = _num(v)
                out[r][c] = math.nan if x is None else x
    return out


def _inverse4(a: list) -> Optional[list]:
    """nalgebra's 4 × 4 `try_inverse` (cofactors, then × 1/det), operation for operation in float64, so that the
    labels come out bit for bit; None when the determinant is 0. `m` below is nalgebra's column-major slice."""
    m = [a[k % 4][k // 4] for k in range(16)]
    out = [[0.0] * 4 for _ in range(4)]
    cofactor00 = m[5] * m[10] * m[15] - m[5] * m[11] * m[14] - m[9] * m[6] * m[15] + m[9] * m[7] * m[14] + m[13] * m[6] * m[11] - m[13] * m[7] * m[10]
    cofactor01 = -m[4] * m[10] * m[15] + m[4] * m[11] * m[14] + m[8] * m[6] * m[15] - m[8] * m[7] * m[14] - m[12] * m[6] * m[11] + m[12] * m[7] * m[10]
    cofactor02 = m[4] * m[9] * m[15] - m[4] * m[11] * m[13] - m[8] * m[5] * m[15] + m[8] * m[7] * m[13] + m[12] * m[5] * m[11] - m[12] * m[7] * m[9]
    cofactor03 = -m[4] * m[9] * m[14] + m[4] * m[10] * m[13] + m[8] * m[5] * m[14] - m[8] * m[6] * m[13] - m[12] * m[5] * m[10] + m[12] * m[6] * m[9]
    det = m[0] * cofactor00 + m[1] * cofactor01 + m[2] * cofactor02 + m[3] * cofactor03
    if det == 0.0:
        return None
    out[0][0] = cofactor00
    out[1][0] = -m[1] * m[10] * m[15] + m[1] * m[11] * m[14] + m[9] * m[2] * m[15] - m[9] * m[3] * m[14] - m[13] * m[2] * m[11] + m[13] * m[3] * m[10]
    out[2][0] = m[1] * m[6] * m[15] - m[1] * m[7] * m[14] - m[5] * m[2] * m[15] + m[5] * m[3] * m[14] + m[13] * m[2] * m[7] - m[13] * m[3] * m[6]
    out[3][0] = -m[1] * m[6] * m[11] + m[1] * m[7] * m[10] + m[5] * m[2] * m[11] - m[5] * m[3] * m[10] - m[9] * m[2] * m[7] + m[9] * m[3] * m[6]
    out[0][1] = cofactor01
    out[1][1] = m[0] * m[10] * m[15] - m[0] * m[11] * m[14] - m[8] * m[2] * m[15] + m[8] * m[3] * m[14] + m[12] * m[2] * m[11] - m[12] * m[3] * m[10]
    out[2][1] = -m[0] * m[6] * m[15] + m[0] * m[7] * m[14] + m[4] * m[2] * m[15] - m[4] * m[3] * m[14] - m[12] * m[2] * m[7] + m[12] * m[3] * m[6]
    out[3][1] = m[0] * m[6] * m[11] - m[0] * m[7] * m[10] - m[4] * m[2] * m[11] + m[4] * m[3] * m[10] + m[8] * m[2] * m[7] - m[8] * m[3] * m[6]
    out[0][2] = cofactor02
    out[1][2] = -m[0] * m[9] * m[15] + m[0] * m[11] * m[13] + m[8] * m[1] * m[15] - m[8] * m[3] * m[13] - m[12] * m[1] * m[11] + m[12] * m[3] * m[9]
    out[2][2] = m[0] * m[5] * m[15] - m[0] * m[7] * m[13] - m[4] * m[1] * m[15] + m[4] * m[3] * m[13] + m[12] * m[1] * m[7] - m[12] * m[3] * m[5]
    out[0][3] = cofactor03
    out[3][2] = -m[0] * m[5] * m[11] + m[0] * m[7] * m[9] + m[4] * m[1] * m[11] - m[4] * m[3] * m[9] - m[8] * m[1] * m[7] + m[8] * m[3] * m[5]
    out[1][3] = m[0] * m[9] * m[14] - m[0] * m[10] * m[13] - m[8] * m[1] * m[14] + m[8] * m[2] * m[13] + m[12] * m[1] * m[10] - m[12] * m[2] * m[9]
    out[2][3] = -m[0] * m[5] * m[14] + m[0] * m[6] * m[13] + m[4] * m[1] * m[14] - m[4] * m[2] * m[13] - m[12] * m[1] * m[6] + m[12] * m[2] * m[5]
    out[3][3] = m[0] * m[5] * m[10] - m[0] * m[6] * m[9] - m[4] * m[1] * m[10] + m[4] * m[2] * m[9] + m[8] * m[1] * m[6] - m[8] * m[2] * m[5]
    inv_det = 1.0 / det
    return [[v * inv_det for v in row] for row in out]


def _matvec_cols(a: list, x: list, rows: range) -> list:
    """nalgebra's `gemv` (y = a[:, 0]·x0, then y = a[:, j]·xj + y), for the given rows."""
    out = []
    for i in rows:
        y = a[i][0] * x[0]
        for j in range(1, 4):
            y = a[i][j] * x[j] + y
        out.append(y)
    return out


def waypoint_labels(ms: list, i: int, where: str = "") -> np.ndarray:
    """TF++ `get_waypoints`: wp_k = R0ᵀ (t_k − t0) for the PRED_LEN frames after `i`, from the ego matrices, as
    (PRED_LEN, 2) float32 [x, y] (CARLA ego frame, m). Computed as the Rust reader does, (M_i⁻¹ · M_k) · [0, 0, 0, 1]
    in float64 with nalgebra's operation order, then rounded to float32."""
    inv = _inverse4(_ego_matrix(ms[i], where))
    if inv is None:
        raise ValueError(f"{where}: singular ego_matrix at frame {i}")
    out = np.empty((PRED_LEN, 2), np.float32)
    for k in range(PRED_LEN):
        mk = _ego_matrix(ms[i + 1 + k], where)
        # inv · mk column by column (gemm is one gemv per column), rows 0 and 1 are all the label needs.
        prod_cols = [_matvec_cols(inv, [mk[r][c] for r in range(4)], range(2)) for c in range(4)]
        prod = [[prod_cols[c][r] for c in range(4)] for r in range(2)]
        out[k] = _matvec_cols(prod, [0.0, 0.0, 0.0, 1.0], range(2))
    return out


def frame_labels(ms: list, i: int, where: str = "") -> np.ndarray:
    """Frame `i`'s waypoint label (PRED_LEN, 2) float32: the expert's rollout (`expert_waypoints`, DAgger data) when
    the frame has one, else TF++'s driven future (`waypoint_labels`)."""
    m = ms[i]
    if not (isinstance(m, dict) and "expert_waypoints" in m):
        return waypoint_labels(ms, i, where)
    bad = f"{where}: frame {i}'s expert_waypoints is not {PRED_LEN} [x, y] pairs"
    rows = m["expert_waypoints"]
    if not (isinstance(rows, list) and len(rows) == PRED_LEN):
        raise ValueError(bad)
    out = np.empty((PRED_LEN, 2), np.float32)
    for k, row in enumerate(rows):
        xy = [_num(v) for v in row] if isinstance(row, list) and len(row) == 2 else [None]
        if None in xy:
            raise ValueError(bad)
        out[k] = xy
    return out


def _libm_f32(name):
    """glibc's float32 `sinf` / `cosf`, the functions Rust's `f32::sin_cos` calls, so that the twin's rotation (and
    with it every LiDAR bin) comes out bit for bit; None where libm cannot be loaded."""
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
        f = getattr(lib, name)
    except (OSError, AttributeError):
        return None
    f.restype, f.argtypes = ctypes.c_float, [ctypes.c_float]
    return f


_SINF, _COSF = _libm_f32("sinf"), _libm_f32("cosf")
_RADS_PER_DEG_F32 = np.float32(np.float32(math.pi) / np.float32(180.0))  # Rust's f32::to_radians constant


def _sin_cos_f32(rad: np.float32) -> tuple[np.float32, np.float32]:
    if _SINF is not None:
        return np.float32(_SINF(float(rad))), np.float32(_COSF(float(rad)))
    return np.float32(math.sin(float(rad))), np.float32(math.cos(float(rad)))


def into_shifted_frame(p: np.ndarray, shift_m: float, rot_deg: float) -> np.ndarray:
    """TF++'s camera-shift label transform (`tfpp.md` §7), CARLA ego frame: p' = R(rot)ᵀ · (p − [0, shift]), i.e.
    a point as seen from the virtual ego moved `shift_m` right and turned `rot_deg` clockwise. `p` is (..., 2); the
    arithmetic is float32, in the Rust order."""
    p = np.asarray(p, np.float32)
    s, c = _sin_cos_f32(np.float32(rot_deg) * _RADS_PER_DEG_F32)
    qx, qy = p[..., 0], p[..., 1] - np.float32(shift_m)
    return np.stack([c * qx + s * qy, -s * qx + c * qy], -1).astype(np.float32)


# ---------------------------------------------------------------- sensors
def read_laz(path: Path) -> np.ndarray:
    """A frame's LiDAR points (N, 3) float32, CARLA ego frame, z up from the ground: the scaled coordinates
    (integer · scale + offset, float64) cast to float32, as the Rust `las` reader gives them. Decompressed with the
    single-threaded lazrs backend: laspy's default (lazrs-parallel) starts a rayon pool, and DataLoader workers
    forked after it hang."""
    import laspy

    las = laspy.read(path, laz_backend=laspy.LazBackend.Lazrs)
    return np.stack([np.asarray(las.x, np.float64), np.asarray(las.y, np.float64), np.asarray(las.z, np.float64)], 1).astype(np.float32)


def lidar_histogram(points: np.ndarray) -> np.ndarray:
    """TF++'s LiDAR BEV histogram (`tfpp.md` §3) of ego-frame points, as hit counts (1, 256, 256) uint8, clipped at
    5 (the model input is counts / 5).

    The Rust sample set hands the points to the node's LiDAR preprocessing as a PointCloud2 would carry them: into the
    LiDAR's REP-103 frame (y mirrored, 2.5 m down) and back (identity rotation, 2.5 m up). x and y survive that
    exactly, z becomes fl(fl(z − 2.5) + 2.5), which can move a point at the 0.2 m split by one float32 step; this
    repeats that arithmetic so that the bins are the Rust ones. Binning is numpy `histogramdd`'s: half-open cells,
    the last one closed."""
    p = np.asarray(points, np.float32).reshape(-1, 3)
    x, y = p[:, 0], p[:, 1]
    z_sensor = p[:, 2] - LIDAR_MOUNT_Z_M
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(z_sensor)
    z = z_sensor + LIDAR_MOUNT_Z_M
    keep = finite & (z > LIDAR_SPLIT_HEIGHT_M) & (z < LIDAR_MAX_HEIGHT_M)

    def bins(v):
        u = (v + LIDAR_HALF_EXTENT_M) * LIDAR_PIXELS_PER_METER
        ok = (u >= 0) & (u <= np.float32(LIDAR_SIDE))
        return np.minimum(np.floor(np.where(ok, u, 0)).astype(np.int64), LIDAR_SIDE - 1), ok

    with np.errstate(invalid="ignore", over="ignore"):
        row, ok_r = bins(y)
        col, ok_c = bins(x)
    keep &= ok_r & ok_c
    counts = np.bincount(row[keep] * LIDAR_SIDE + col[keep], minlength=LIDAR_SIDE * LIDAR_SIDE)
    return np.minimum(counts, int(LIDAR_MAX_HITS)).astype(np.uint8).reshape(1, LIDAR_SIDE, LIDAR_SIDE)


JPEG_DECODERS = ("exact", "pil")


def _zune_idct_1d(s, bias):
    """One pass of zune-jpeg's integer IDCT (stb_image's, 12-bit constants) over the 8 inputs `s`, int32 wrapping."""
    p1 = (s[2] + s[6]) * np.int32(2217)
    t2 = p1 + s[6] * np.int32(-7567)
    t3 = p1 + s[2] * np.int32(3135)
    t0 = (s[0] + s[4]) << 12
    t1 = (s[0] - s[4]) << 12
    x0, x3, x1, x2 = t0 + t3 + bias, t0 - t3 + bias, t1 + t2 + bias, t1 - t2 + bias
    t0, t1, t2, t3 = s[7], s[5], s[3], s[1]
    p3, p4, p1, p2 = t0 + t2, t1 + t3, t0 + t3, t1 + t2
    p5 = (p3 + p4) * np.int32(4816)
    t0, t1, t2, t3 = t0 * np.int32(1223), t1 * np.int32(8410), t2 * np.int32(12586), t3 * np.int32(6149)
    p1, p2 = p5 + p1 * np.int32(-3685), p5 + p2 * np.int32(-10497)
    p3, p4 = p3 * np.int32(-8034), p4 * np.int32(-1597)
    t3, t2, t1, t0 = t3 + p1 + p4, t2 + p2 + p3, t1 + p2 + p4, t0 + p1 + p3
    return [x0 + t3, x1 + t2, x2 + t1, x3 + t0, x3 - t0, x2 - t1, x1 - t2, x0 - t3]


def _zune_idct(coef: np.ndarray) -> np.ndarray:
    """zune-jpeg's IDCT of dequantised blocks (..., 8, 8) (natural order, [vertical, horizontal] frequency): columns
    first (>> 10), then rows with the level shift (>> 17), clamped to 0..255. Its 1×1 and 4×4 shortcuts compute the
    same integers, so the full transform stands for all three. Worked on (8, 8, blocks) so that every operand is a
    contiguous run of blocks."""
    c = np.ascontiguousarray(coef.astype(np.int32).reshape(-1, 8, 8).transpose(1, 2, 0))
    v = np.stack([x >> 10 for x in _zune_idct_1d([c[k] for k in range(8)], np.int32(512))], 0)
    h = _zune_idct_1d([v[:, k] for k in range(8)], np.int32(512 + 65536 + (128 << 17)))
    return np.clip(np.stack([x >> 17 for x in h], 1), 0, 255).transpose(2, 0, 1).reshape(coef.shape)


def _decode_jpeg_exact(path: Path) -> np.ndarray:
    """A baseline 4:4:4 YCbCr JPEG decoded bit for bit as the Rust trainer decodes it (`image` 0.25 → zune-jpeg
    0.5): the quantised DCT coefficients are read losslessly with libjpeg (`jpeglib`), then dequantised, inverse
    transformed with zune-jpeg's integer IDCT and converted with its 14-bit BT.601 full-range YCbCr → RGB (round
    constant 8191, clamped). libjpeg-turbo's own IDCT and colour conversion (PIL) differ from it by a grey level or a
    few on about 0.2 % of the values."""
    try:
        import jpeglib
    except ImportError as e:
        raise ImportError("the exact JPEG decode needs `jpeglib` (pip install jpeglib); jpeg='pil' decodes with "
                          "libjpeg-turbo instead, a few grey levels off the Rust decode on ~0.2 % of the values") from e
    d = jpeglib.read_dct(str(path))
    sampling = np.asarray(d.samp_factor)
    if d.num_components != 3 or str(d.jpeg_color_space) != "JCS_YCbCr" or d.progressive_mode or np.any(sampling != 1):
        raise ValueError(f"{path}: the exact decode covers baseline 4:4:4 YCbCr JPEGs (what `sim collect` writes); "
                         f"this one is {d.jpeg_color_space}, sampling {sampling.tolist()}, progressive "
                         f"{bool(d.progressive_mode)}: use jpeg='pil'")
    qt = np.asarray(d.qt).astype(np.int32)
    coef = np.stack([np.asarray(c).astype(np.int32) * qt[int(q)] for c, q in zip((d.Y, d.Cb, d.Cr), np.asarray(d.quant_tbl_no))])
    blocks = _zune_idct(coef)  # (3, block rows, block cols, 8, 8)
    _, bh, bw = blocks.shape[:3]
    planes = blocks.transpose(0, 1, 3, 2, 4).reshape(3, bh * 8, bw * 8)[:, :d.height, :d.width]
    y, cb, cr = planes[0], planes[1] - 128, planes[2] - 128
    y0 = y * 16384 + 8191
    rgb = np.stack([(y0 + cr * 22970) >> 14, (y0 + cr * -11700 + cb * -5638) >> 14, (y0 + cb * 29032) >> 14], -1)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def read_rgb(path: Path, jpeg: str = "exact") -> np.ndarray:
    """A camera jpg as (H, W, 3) uint8 RGB. `jpeg`: "exact" reproduces the Rust decoder bit for bit (baseline
    4:4:4 JPEGs, as `sim collect` writes them; needs `jpeglib`), "pil" decodes with PIL / libjpeg-turbo (any JPEG,
    e.g. the public TF++ data's; a grey level or a few off the Rust decode on ~0.2 % of the values)."""
    if jpeg == "exact":
        return _decode_jpeg_exact(path)
    if jpeg != "pil":
        raise ValueError(f"jpeg must be one of {JPEG_DECODERS}, is {jpeg!r}")
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def resize_image(rgb: np.ndarray, image_hw: Sequence[int]) -> torch.Tensor:
    """(H, W, 3) uint8 RGB → the model-size image (3, h, w) uint8, as the Rust sample set stores it: libtorch's
    antialiased bilinear resize (`_upsample_bilinear2d_aa`, align_corners false, no scale factors) of the float
    0..255 planes, rounded half to even and clamped; no resize when the size already matches."""
    h, w = int(image_hw[0]), int(image_hw[1])
    t = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).unsqueeze(0).float()
    if tuple(t.shape[2:]) != (h, w):
        t = F.interpolate(t, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
    return t.round().clamp(0.0, 255.0).to(torch.uint8).squeeze(0)


def read_bev_semantics(path: Path) -> np.ndarray:
    """A BEV semantic label PNG (256 × 256 8-bit grey class ids < 11, LiDAR-histogram orientation) as uint8."""
    with Image.open(path) as im:
        if im.mode != "L":
            raise ValueError(f"{path}: BEV semantics must be an 8-bit grey PNG, is mode {im.mode}")
        a = np.asarray(im)
    if a.shape != (BEV_SIDE, BEV_SIDE):
        raise ValueError(f"{path}: BEV semantics must be {BEV_SIDE} x {BEV_SIDE}, is {a.shape[1]} x {a.shape[0]}")
    if a.size and int(a.max()) >= BEV_CLASSES:
        raise ValueError(f"{path}: class id {int(a.max())} out of range (TF++ has {BEV_CLASSES} BEV classes)")
    return a


def camera_visible(fov_deg: float = CAMERA_FOV_DEG, cam_x: float = CAMERA_POS_X) -> np.ndarray:
    """TF++'s `valid_bev_pixels` (256, 256) bool: the BEV pixels whose centre lies inside the camera's horizontal
    field of view (apex at the camera, `cam_x` m along x). About 34.8 % of the grid for the TF++ rig."""
    t = math.tan(math.radians(fov_deg) / 2.0)
    centre = (np.arange(BEV_SIDE, dtype=np.float64) + 0.5) / BEV_PIXELS_PER_METER - BEV_HALF_M
    x = centre[None, :] - cam_x  # columns ↔ x
    y = centre[:, None]  # rows ↔ y
    return (x > 0.0) & (np.abs(y) <= t * x)


def bev_targets(labels: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """Cross-entropy targets from uint8 class ids: int64, IGNORE (−100) where the camera does not see."""
    return torch.where(visible, labels.to(torch.int64), torch.full((), IGNORE, dtype=torch.int64))


# ---------------------------------------------------------------- the dataset
class TfppDataset(torch.utils.data.Dataset):
    """The training samples of `routes` (TF++ layout), one per item, equal to the rows of the Rust sample set.

    Items are dicts of tensors: `image` (3, H, W) uint8 RGB at `image_hw`; `lidar` (1, 256, 256) float32, the
    histogram counts / 5; `target_point` (2,), `speed` (1,), `waypoints` (8, 2) float32 (CARLA ego frame, m, m/s);
    `command` (6,) float32, the one-hot of the measurements' `command` (TF++'s RoadOption of the previous target point);
    with BEV labels, `bev` (256, 256) int64 class ids with −100 outside the camera-visible mask.

    Index scheme (the Rust sample set's rows): items 0..frames are the plain frames of every route in route order; with
    `twins`, item i + frames is frame i's camera-shift twin (`rgb_augmented/`, `bev_semantics_augmented/`, the
    target point, waypoints and LiDAR points moved into the shifted frame). A trainer swaps frame i for its twin with
    probability p by asking for i + frames (endfuser_torch.train's epoch plan); `get(i, shifted=True)` does the same by
    frame index.

    `bev`: True needs a label for every frame (and twin), False never loads them, None (default) loads them when
    every frame has one (the Rust sample set's all-or-nothing rule). `jpeg`: the camera decode (`read_rgb`), "exact"
    (the Rust decode bit for bit) or "pil".
    """

    def __init__(self, routes: Sequence[Route], image_hw: Sequence[int], *, twins: bool = False,
                 bev: Optional[bool] = None, jpeg: str = "exact"):
        if jpeg not in JPEG_DECODERS:
            raise ValueError(f"jpeg must be one of {JPEG_DECODERS}, is {jpeg!r}")
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.twins = bool(twins)
        self.jpeg = jpeg
        dirs, frames, tps, speeds, commands, wps, shifts = [], [], [], [], [], [], []
        for route in routes:
            ms = read_measurements(route)
            where = str(route.dir)
            for i in sample_indices(ms)[::max(route.stride, 1)]:
                m = ms[i]
                tp = _get(m, "target_point")
                if not isinstance(tp, list):
                    raise ValueError(f"{where}: frame {i} has no target_point")
                tp = [_num(_get(tp, 0)), _num(_get(tp, 1))]
                speed = _num(_get(m, "speed"))
                if speed is None:
                    raise ValueError(f"{where}: frame {i} has no speed")
                command = _get(m, "command")
                if not isinstance(command, int) or isinstance(command, bool):
                    raise ValueError(f"{where}: frame {i} has no integer command (TF++'s RoadOption code)")
                if self.twins:
                    sh = [_num(_get(m, k)) for k in ("augmentation_translation", "augmentation_rotation")]
                    if None in sh:
                        raise ValueError(f"{where}: frame {i} has no augmentation_translation / _rotation "
                                         "(collected with --no-shift-camera?)")
                    shifts.append(sh)
                dirs.append(str(route.dir))
                frames.append(i)
                tps.append([math.nan if v is None else v for v in tp])
                speeds.append(speed)
                commands.append(command)
                wps.append(frame_labels(ms, i, where))
        if not dirs:
            raise ValueError(f"the routes have no usable frames (each needs more than {SKIP_FIRST + PRED_LEN + 1} saved frames)")
        self.route_dirs = sorted(set(dirs), key=_path_key)
        index = {d: k for k, d in enumerate(self.route_dirs)}
        self.route_of = np.array([index[d] for d in dirs], np.int64)
        self.frame_of = np.array(frames, np.int64)
        self.target_points = np.array(tps, np.float64).astype(np.float32)
        self.speeds = np.array(speeds, np.float64).astype(np.float32)
        self.commands = command_one_hot(commands)
        self.waypoints = np.stack(wps).astype(np.float32)
        self.shifts = np.array(shifts, np.float64).astype(np.float32) if self.twins else None
        self.frames = len(dirs)

        def path(k, sub, ext):
            return Path(self.route_dirs[self.route_of[k]]) / sub / f"{self.frame_of[k]:04d}.{ext}"

        if bev is False:
            self.bev = False
        else:
            has = [path(k, "bev_semantics", "png").exists() for k in range(self.frames)]
            if self.twins:
                for k in range(self.frames):
                    if has[k] and not path(k, "bev_semantics_augmented", "png").exists():
                        raise ValueError(f"{path(k, 'bev_semantics_augmented', 'png')} missing (the plain frame has its BEV label)")
            if bev and not all(has):
                raise ValueError(f"BEV labels asked for, but {has.count(False)} of {self.frames} frames have no "
                                 f"bev_semantics/ label (e.g. {path(has.index(False), 'bev_semantics', 'png')})")
            self.bev = all(has)
        self._visible = camera_visible() if self.bev else None

    def __len__(self) -> int:
        return 2 * self.frames if self.twins else self.frames

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"item {index} of {len(self)}")
        return self.get(index % self.frames, shifted=index >= self.frames)

    def get(self, frame: int, shifted: bool = False) -> dict:
        """Frame `frame`'s sample (0 ≤ frame < `frames`), or its camera-shift twin when `shifted`."""
        if shifted and not self.twins:
            raise ValueError("camera-shift twins need TfppDataset(..., twins=True)")
        d = Path(self.route_dirs[self.route_of[frame]])
        i = int(self.frame_of[frame])
        points = read_laz(d / "lidar" / f"{i:04d}.laz")
        tp, wps = self.target_points[frame], self.waypoints[frame]
        rgb_dir, bev_dir = "rgb", "bev_semantics"
        if shifted:
            t, r = self.shifts[frame]
            xy = into_shifted_frame(points[:, :2], t, r)
            points = np.concatenate([xy, points[:, 2:]], 1)
            tp, wps = into_shifted_frame(tp, t, r), into_shifted_frame(wps, t, r)
            rgb_dir, bev_dir = "rgb_augmented", "bev_semantics_augmented"
        out = {
            "image": resize_image(read_rgb(d / rgb_dir / f"{i:04d}.jpg", self.jpeg), self.image_hw),
            "lidar": torch.from_numpy(lidar_histogram(points)).float() / LIDAR_MAX_HITS,
            "target_point": torch.from_numpy(np.array(tp, np.float32)),
            "speed": torch.tensor([self.speeds[frame]], dtype=torch.float32),
            "command": self.commands[frame].clone(),
            "waypoints": torch.from_numpy(np.array(wps, np.float32)),
        }
        if self.bev:
            labels = torch.from_numpy(read_bev_semantics(d / bev_dir / f"{i:04d}.png").copy())
            out["bev"] = bev_targets(labels, torch.from_numpy(self._visible))
        return out
