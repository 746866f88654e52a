"""Convert a carla_garage TransFuser++ (TF++) training checkpoint into the backbone file EnDfuser loads.

    .venv/bin/python -m endfuser_torch.convert_tfpp CKPT_DIR_OR_PTH --out OUT.safetensors [--pth model_0030.pth]
        [--endfuser target/release/endfuser] [--unsafe-load]

CKPT_DIR_OR_PTH is a TF++ logdir holding one `model_*.pth` (several are an ensemble: name one with `--pth`), or a
`.pth` file; the run's `config.pickle` and/or `args.txt` are read from the same folder. Before anything is written the
run's settings and the tensors are checked against what our backbone (the `tfpp` preset, endfuser_torch.model.Backbone
with timm's regnety_032) can load; anything it cannot represent is refused with the setting or tensor named. The preset comes from the endfuser binary
(`endfuser config tfpp`), the one home of the presets. The .pth is read with torch.load(weights_only=True) unless
--unsafe-load allows a checkpoint that pickles more than tensors.

Writes, all or nothing:
- OUT.safetensors: the `backbone.*` tensors with that prefix (and DDP's `module.`) stripped, the layout
  `endfuser features --backbone` and `endfuser train --init-backbone` load strictly. The heads are dropped.
- OUT.yaml: the full model config, `endfuser config tfpp` adjusted to the run's camera size where it differs.
- OUT.json: provenance (source, sha256, the settings read and where from, what was dropped).
"""
import argparse
import collections
import copy
import hashlib
import json
import math
import os
import pathlib
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
import yaml
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BIN = ROOT / "target" / "release" / "endfuser"
PRESET = "tfpp"
LIDAR_STEM = "lidar_encoder.stem.conv.weight"

# carla_garage GlobalConfig defaults (../shared/reference/tfpp.md) of the settings that decide which tensors the
# backbone has, or what its LiDAR / image inputs mean. A run whose config differs is refused unless noted.
TENSOR_SETTINGS = {
    "use_ground_plane": False,
    "lidar_seq_len": 1,
    "image_architecture": "regnety_032",
    "lidar_architecture": "regnety_032",
    # A different camera size is not refused: it sets the config's image_size and img_anchors (size / 32), provided
    # the fusion position embeddings have that many image tokens.
    "camera_width": 1024,
    "camera_height": 256,
}
# Checked only where the run's config states them: these change what a LiDAR pixel or an image value means, not the
# tensors, and our preprocessing (src/preprocess) is fixed to the defaults.
INPUT_SETTINGS = {
    "pixels_per_meter": 4.0,
    "min_x": -32.0,
    "max_x": 32.0,
    "min_y": -32.0,
    "max_y": 32.0,
    "lidar_split_height": 0.2,
    "hist_max_per_pixel": 5.0,
    "normalize_imagenet": True,
}
# Derived in GlobalConfig from the sizes above; when pickled they are what the run's model was built with.
ANCHOR_SETTINGS = ["img_vert_anchors", "img_horz_anchors", "lidar_vert_anchors", "lidar_horz_anchors"]


def log(msg):
    print(msg, file=sys.stderr)


# ---------------------------------------------------------------- the run's config
class Opaque:
    """Stands in for every class of the pickle that we do not know (carla_garage's GlobalConfig and whatever it
    refers to): it keeps the pickled state as attributes and runs no code of the original."""

    _pickled_as = "?"

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __init__(self, *args, **kwargs):
        if args or kwargs:
            self._args = (args, kwargs)

    def __setstate__(self, state):
        # Plain objects pickle their __dict__; classes with __slots__ pickle (dict or None, slots dict).
        if isinstance(state, tuple) and len(state) == 2 and all(s is None or isinstance(s, dict) for s in state):
            for part in state:
                self.__dict__.update(part or {})
        elif isinstance(state, dict):
            self.__dict__.update(state)
        else:
            self._state = state


def _safe_globals():
    import numpy as np

    safe = {("builtins", n): getattr(__import__("builtins"), n) for n in
            ["set", "frozenset", "complex", "bytearray", "slice", "range", "list", "dict", "tuple", "int", "float", "str", "bool", "bytes"]}
    safe.update({("collections", n): getattr(collections, n) for n in ["OrderedDict", "defaultdict", "deque", "Counter"]})
    safe.update({("pathlib", n): getattr(pathlib, n) for n in ["Path", "PosixPath", "PurePosixPath", "WindowsPath", "PureWindowsPath"]})
    # numpy arrays and scalars pickle through these (numpy 2 names its core `numpy._core`, older ones `numpy.core`).
    multiarray = (np._core if hasattr(np, "_core") else np.core).multiarray
    for core in ["numpy.core.multiarray", "numpy._core.multiarray"]:
        safe[(core, "_reconstruct")] = multiarray._reconstruct
        safe[(core, "scalar")] = multiarray.scalar
    safe[("numpy", "dtype")] = np.dtype
    safe[("numpy", "ndarray")] = np.ndarray
    safe[("copyreg", "_reconstructor")] = __import__("copyreg")._reconstructor
    return safe


class ConfigUnpickler(pickle.Unpickler):
    """Never imports: known containers and numpy come from a fixed table, every other global becomes an `Opaque`
    subclass carrying the original's name."""

    def __init__(self, f):
        super().__init__(f)
        self.safe = _safe_globals()
        self.opaque = {}

    def find_class(self, module, name):
        if (module, name) in self.safe:
            return self.safe[(module, name)]
        key = f"{module}.{name}"
        if key not in self.opaque:
            self.opaque[key] = type(name, (Opaque,), {"_pickled_as": key})
        return self.opaque[key]


def read_config_pickle(path):
    with open(path, "rb") as f:
        obj = ConfigUnpickler(f).load()
    attrs = obj if isinstance(obj, dict) else getattr(obj, "__dict__", None)
    if not isinstance(attrs, dict):
        raise SystemExit(f"{path}: holds a {type(obj).__name__}, not a pickled GlobalConfig")
    return attrs, getattr(obj, "_pickled_as", type(obj).__name__)


def read_args_txt(path):
    try:
        args = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"{path}: not the JSON of training arguments ({e})")
    if not isinstance(args, dict):
        raise SystemExit(f"{path}: not the JSON of training arguments (a {type(args).__name__})")
    return args


def plain(v):
    """Config values as JSON-able Python scalars (numpy scalars and 0-d arrays included)."""
    if hasattr(v, "item") and getattr(v, "size", 1) == 1:
        return v.item()
    return v


def as_type(name, v, like):
    """Coerce a config value to the type of its default; argparse-made args.txt stores flags as 0/1 or strings."""
    v = plain(v)
    try:
        if isinstance(like, bool):
            if isinstance(v, str):
                if v.strip().lower() in ("1", "true", "yes"):
                    return True
                if v.strip().lower() in ("0", "false", "no"):
                    return False
                raise ValueError(v)
            if isinstance(v, (bool, int, float)) and v in (0, 1):
                return bool(v)
            raise ValueError(v)
        if isinstance(like, int):
            f = float(v)
            if f != int(f):
                raise ValueError(v)
            return int(f)
        if isinstance(like, float):
            return float(v)
        return str(v)
    except (TypeError, ValueError, OverflowError):
        raise SystemExit(f"config setting {name}={v!r} is not a {type(like).__name__}")


def read_settings(folder):
    """{setting: (value, where from)} from config.pickle, else args.txt, else the carla_garage default."""
    sources, files = [], {}
    for fname, reader in [("config.pickle", read_config_pickle), ("args.txt", read_args_txt)]:
        p = folder / fname
        if p.is_file():
            got = reader(p)
            attrs = got[0] if fname == "config.pickle" else got
            what = f" ({got[1]}, {len(attrs)} attributes)" if fname == "config.pickle" else f" ({len(attrs)} keys)"
            log(f"read {p}{what}")
            sources.append((fname, attrs))
            files[fname] = {"path": str(p.resolve()), "sha256": sha256(p)}
    if not sources:
        log(f"warning: neither config.pickle nor args.txt beside the checkpoint in {folder}: assuming the carla_garage "
            "defaults of tfpp.md for every setting")
    settings, defaulted = {}, []
    for name, default in {**TENSOR_SETTINGS, **INPUT_SETTINGS}.items():
        found = [(src, as_type(name, attrs[name], default)) for src, attrs in sources if name in attrs]
        if found:
            src, value = found[0]
            for other, v in found[1:]:
                if v != value:
                    log(f"warning: {name}={value!r} in {src} but {v!r} in {other}; using {src}")
            settings[name] = (value, src)
        else:
            settings[name] = (default, "default")
            if name in TENSOR_SETTINGS:
                defaulted.append(name)
    for name in ANCHOR_SETTINGS:
        found = [(src, as_type(name, attrs[name], 0)) for src, attrs in sources if name in attrs]
        if found:
            settings[name] = found[0][::-1]
    if sources and defaulted:
        log(f"warning: the run's config does not state {', '.join(defaulted)}; assuming the carla_garage defaults "
            f"({', '.join(f'{n}={TENSOR_SETTINGS[n]!r}' for n in defaulted)})")
    return settings, files


def check_settings(settings, preset):
    """Problems with the run's settings, and the (image_size, img_anchors) the config needs."""
    problems = []

    def bad(name, why):
        value, src = settings[name]
        problems.append(f"{name}={value!r} ({src}): {why}")

    if settings["use_ground_plane"][0]:
        bad("use_ground_plane", "the LiDAR input has 2 channels (below and above ground); our LiDAR preprocessing "
                                "makes only the single 'above' channel")
    if settings["lidar_seq_len"][0] != 1:
        bad("lidar_seq_len", "a stack of LiDAR frames; our backbone takes a single LiDAR frame")
    for name in ["image_architecture", "lidar_architecture"]:
        if settings[name][0] != "regnety_032":
            bad(name, "our backbone is timm's regnety_032 only")
    for name, want in INPUT_SETTINGS.items():
        got = settings[name][0]
        same = got == want if isinstance(want, bool) else math.isclose(got, want, rel_tol=1e-6)
        if not same:
            bad(name, f"our input preprocessing uses {name}={want!r}")
    h, w = settings["camera_height"][0], settings["camera_width"][0]
    for name, v in [("camera_height", h), ("camera_width", w)]:
        if v <= 0 or v % 32:
            bad(name, "not a positive multiple of 32, the backbone's image stride")
    anchors = [settings.get("img_vert_anchors", (h // 32,))[0], settings.get("img_horz_anchors", (w // 32,))[0]]
    for name, want in zip(["lidar_vert_anchors", "lidar_horz_anchors"], preset["backbone"]["lidar_anchors"]):
        if name in settings and settings[name][0] != want:
            bad(name, f"our 256 x 256 LiDAR grid pools to {want} tokens per side")
    return problems, [h, w], anchors


# ---------------------------------------------------------------- the checkpoint
def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 24), b""):
            h.update(chunk)
    return h.hexdigest()


def find_checkpoint(arg, pth):
    p = Path(arg)
    if p.is_dir():
        if pth:
            chosen = p / pth  # an absolute --pth stays itself
            if not chosen.is_file():
                raise SystemExit(f"--pth {pth}: no such file in {p}")
            return chosen, chosen.parent
        models = sorted(p.glob("model_*.pth"))
        if not models:
            raise SystemExit(f"{p}: no model_*.pth in this folder")
        if len(models) > 1:
            names = ", ".join(m.name for m in models)
            raise SystemExit(f"{p}: {len(models)} checkpoints ({names}) are an ensemble; name the one to convert with --pth")
        return models[0], p
    if pth:
        raise SystemExit("--pth names a checkpoint inside a folder; the argument is already a file")
    if not p.is_file():
        raise SystemExit(f"{p}: no such file or folder")
    return p, p.parent


def load_state_dict(path, unsafe):
    try:
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError as e:
            if "mmap" not in str(e):
                raise
            sd = torch.load(path, map_location="cpu", weights_only=True)  # the pre-zip format cannot be mapped
    except pickle.UnpicklingError as e:
        if not unsafe:
            raise SystemExit(f"{path}: not loadable as plain weights (torch.load weights_only=True: {str(e).splitlines()[0]}); "
                             "if you trust the file, rerun with --unsafe-load")
        log(f"warning: {path} holds more than tensors; loading it with full unpickling (--unsafe-load)")
        sd = torch.load(path, map_location="cpu", weights_only=False)
    except (RuntimeError, OSError, EOFError, ValueError) as e:
        raise SystemExit(f"{path}: cannot be read by torch.load: {e}")
    if not isinstance(sd, dict) or not all(isinstance(k, str) and torch.is_tensor(v) for k, v in sd.items()):
        raise SystemExit(f"{path}: not a state dict (a mapping of names to tensors) but a {type(sd).__name__}")
    return sd


def split_backbone(sd):
    """(backbone tensors without `backbone.`, dropped key counts per top-level module, the prefix stripped)."""
    prefix = "module." if sd and all(k.startswith("module.") for k in sd) else ""
    backbone, dropped = {}, collections.Counter()
    for k, v in sd.items():
        k = k[len(prefix):]
        if k.startswith("backbone."):
            backbone[k[len("backbone."):]] = v
        else:
            dropped[k.split(".")[0]] += 1
    return backbone, dropped, prefix


def expected_tensors(cfg):
    """{name: (shape, dtype)} of our backbone for `cfg`, from the reference model built without allocating."""
    from endfuser_torch.model import Backbone

    with torch.device("meta"):
        bb = Backbone(cfg, use_timm=True)
    return {k: (tuple(v.shape), v.dtype) for k, v in bb.state_dict().items()}


def check_tensors(backbone, expected, settings):
    """Problems with the tensors, and the tensors as our loader wants them (float32 floats, int64 counters)."""
    problems, out, cast = [], {}, []
    missing = sorted(set(expected) - set(backbone))
    extra = sorted(set(backbone) - set(expected))
    if not backbone:
        problems.append("no backbone.* tensors at all: not a TF++ checkpoint")
    elif missing:
        problems.append(f"{len(missing)} backbone tensors missing: {', '.join(missing[:8])}{' ...' if len(missing) > 8 else ''}")
    if extra:
        problems.append(f"{len(extra)} backbone tensors our backbone does not have: {', '.join(extra[:8])}{' ...' if len(extra) > 8 else ''}")
    gp, seq = settings["use_ground_plane"][0], settings["lidar_seq_len"][0]
    for k in sorted(set(expected) & set(backbone)):
        t, (shape, dtype) = backbone[k], expected[k]
        if k == LIDAR_STEM and t.dim() == 4:
            # The LiDAR stem's in-channels are the run's LiDAR input layout: compare them with the run's config first,
            # so that a checkpoint contradicting its own config is named as such.
            implied = (2 if gp else 1) * seq
            if t.shape[1] != implied:
                problems.append(f"tensor {k} takes {t.shape[1]} LiDAR channels, but the run's config "
                                f"(use_ground_plane={gp}, lidar_seq_len={seq}) implies {implied}: the checkpoint contradicts its config")
            elif (t.shape[0], *t.shape[2:]) == (shape[0], *shape[2:]) and t.shape[1] != shape[1]:
                continue  # refused by its setting already
        if tuple(t.shape) != shape:
            hint = " (the fusion position embedding: image tokens + LiDAR tokens)" if k.endswith("pos_emb") else ""
            problems.append(f"tensor {k}: shape {list(t.shape)} in the checkpoint, our backbone expects {list(shape)}{hint}")
            continue
        if dtype.is_floating_point != t.dtype.is_floating_point or t.dtype.is_complex or t.dtype == torch.bool:
            problems.append(f"tensor {k}: dtype {t.dtype}, our backbone expects {dtype}")
            continue
        if t.dtype != dtype:
            cast.append(f"{k} ({t.dtype})")
        out[k] = t.to(dtype).contiguous()
    return problems, out, cast


def non_finite(tensors):
    return [f"tensor {k}: holds NaN or Inf" for k, t in tensors.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]


# ---------------------------------------------------------------- output
def preset_config(binary):
    if not Path(binary).is_file():
        raise SystemExit(f"{binary}: the endfuser binary is needed for the `{PRESET}` preset (build it, or pass --endfuser)")
    r = subprocess.run([str(binary), "config", PRESET], capture_output=True, text=True, env={**os.environ, "RUST_LOG": "warn"})
    if r.returncode != 0:
        raise SystemExit(f"`{binary} config {PRESET}` failed: {r.stderr.strip()}")
    return yaml.safe_load(r.stdout)


def write_all(files):
    """Write {path: bytes-writer} via temporary files renamed at the end, so a failure leaves none of them."""
    tmps = {}
    umask = os.umask(0)
    os.umask(umask)
    try:
        for path, writer in files.items():
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
            os.close(fd)
            tmps[path] = Path(tmp)
            writer(Path(tmp))
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would make the weights private to the converting user
        for path, tmp in tmps.items():
            os.replace(tmp, path)
    finally:
        for tmp in tmps.values():
            tmp.unlink(missing_ok=True)


def convert(argv=None):
    ap = argparse.ArgumentParser(prog="python -m endfuser_torch.convert_tfpp", description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="TF++ logdir with one model_*.pth, or a .pth file (config read from its folder)")
    ap.add_argument("--out", required=True, type=Path, help="OUT.safetensors; OUT.yaml and OUT.json are written beside it")
    ap.add_argument("--pth", help="which model_*.pth of a folder holding several (an ensemble)")
    ap.add_argument("--endfuser", default=DEFAULT_BIN, type=Path, help=f"the endfuser binary (default {DEFAULT_BIN})")
    ap.add_argument("--unsafe-load", action="store_true", help="allow a .pth that holds more than tensors (runs its pickle)")
    a = ap.parse_args(argv)
    if a.out.suffix != ".safetensors":
        raise SystemExit(f"--out {a.out}: must end in .safetensors (the sidecars take its stem)")

    pth, folder = find_checkpoint(a.checkpoint, a.pth)
    others = [m for m in sorted(folder.glob("model_*.pth")) if m.name != pth.name]
    if others:
        log(f"note: {folder} holds {len(others)} more model_*.pth (an ensemble); converting only {pth.name}")
    settings, cfg_files = read_settings(folder)
    preset = preset_config(a.endfuser)
    problems, image_size, img_anchors = check_settings(settings, preset)
    cfg = copy.deepcopy(preset)
    adjusted = {}
    if image_size != cfg["backbone"]["image_size"] or img_anchors != cfg["backbone"]["img_anchors"]:
        if img_anchors[0] > 0 and img_anchors[1] > 0:
            cfg["backbone"]["image_size"], cfg["backbone"]["img_anchors"] = image_size, img_anchors
            adjusted = {"image_size": image_size, "img_anchors": img_anchors}

    log(f"loading {pth}")
    sd = load_state_dict(pth, a.unsafe_load)
    backbone, dropped, prefix = split_backbone(sd)
    tensor_problems, out, cast = check_tensors(backbone, expected_tensors(cfg), settings)
    if adjusted and any(p.startswith("tensor transformers.") and "pos_emb" in p for p in tensor_problems):
        tensor_problems.append(f"the run's camera {image_size[1]}x{image_size[0]} (image anchors {img_anchors}) does "
                               "not match the checkpoint's fusion position embeddings")
    problems += tensor_problems
    if not problems:
        # Reads every value, so only once nothing else has refused the checkpoint.
        problems = non_finite(out)
    if problems:
        raise SystemExit(f"refusing to convert {pth}:\n" + "\n".join(f"  - {p}" for p in problems))

    digest = sha256(pth)
    provenance = {
        "source": str(pth.resolve()),
        "source_sha256": digest,
        "config_files": cfg_files,
        "settings": {k: {"value": v, "from": src} for k, (v, src) in settings.items()},
        "preset": PRESET,
        "config_adjusted": adjusted,
        "stripped_prefix": prefix + "backbone.",
        "backbone_tensors": len(out),
        "dropped_keys": sum(dropped.values()),
        "dropped_by_module": dict(sorted(dropped.items())),
        "cast": cast,
        "torch": torch.__version__,
    }
    out_yaml, out_json = a.out.with_suffix(".yaml"), a.out.with_suffix(".json")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    write_all({
        a.out: lambda p: save_file(dict(sorted(out.items())), str(p)),
        out_yaml: lambda p: p.write_text(yaml.safe_dump(cfg, sort_keys=False)),
        out_json: lambda p: p.write_text(json.dumps(provenance, indent=2) + "\n"),
    })

    n_values = sum(t.numel() for t in out.values())
    drop = ", ".join(f"{k} {n}" for k, n in dropped.most_common())
    log(f"{pth.name} (sha256 {digest[:12]}) -> {a.out}: {len(out)} backbone tensors ({n_values:,} values)"
        + (f", `{prefix}` prefix stripped" if prefix else ""))
    log(f"dropped {sum(dropped.values())} non-backbone tensors: {drop or 'none'}")
    if cast:
        log(f"cast to our dtypes: {len(cast)} tensors ({', '.join(cast[:4])}{' ...' if len(cast) > 4 else ''})")
    log(f"config: preset {PRESET}" + (f", adjusted to the run's camera: {adjusted}" if adjusted else " unchanged")
        + f" -> {out_yaml}; provenance -> {out_json}")
    return provenance


if __name__ == "__main__":
    convert()
