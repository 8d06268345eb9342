"""ONNX export and inference engines for a trained `PoseRegressor`.

- `export_onnx(model, path, height, width, precision)`: an ONNX model (opset 18, dynamic batch) taking
  ``images`` Bx3xHxW float32 RGB in [0, 1] and giving ``position`` Bx3 (metres) and ``quaternion`` Bx4 (unit,
  w-first, w >= 0), both camera-to-world. Precisions: "fp32"; "int8" (ONNX Runtime static QDQ quantisation,
  per-channel weights, uint8 activations calibrated on `calibration_images`, in the INT8_FORMATS format that
  suits this CPU (`choose_int8_format`: u8s8 with VNNI/AMX, u8s8-reduce without, docs/cpus.md); the fully connected
  head stays fp32 so the metre-scale outputs are not quantised; checked against fp32 on the calibration frames
  when built and refused, Int8Refused, beyond INT8_TOLERANCE); "bf16" is refused (ConfigError): ONNX Runtime's
  CPU execution provider has no bfloat16 kernels for Conv/Gemm/MatMul/Add/Relu/pooling (see
  `ort_cpu_runs_bf16_conv`).
- `Localizer(model_or_checkpoint, engine)`: images -> poses with one of ENGINES (torch eager fp32; torch bf16
  trunk + channels_last; torch.compile with freezing of that bf16 trunk; ONNX Runtime fp32 / int8). "auto"
  tries them fastest first (order measured by benchmarks/bench_inference.py) and keeps the first whose poses on
  every frame of a calibration batch stay within `position_tol_m` / `rotation_tol_deg` of eager fp32
  (`pose_deviation`: max, p99, median); bf16 engines only on CPUs with native bf16 (photoloc.cpu).
- `localize_files` / `export_checkpoint`: the functions behind ``photoloc localize`` / ``photoloc export``.
"""

from __future__ import annotations

import copy
import json
import os
import tempfile
import warnings
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import nn

from photoloc.checkpoint import Checkpoint
from photoloc.choices import ENGINES, PRECISIONS
from photoloc.cpu import CpuFeatures, cpu_features
from photoloc.data.files import is_disk_full, require_free, space_error, write_files_atomic
from photoloc.data.frames import resize_image
from photoloc.data.images import read_colors
from photoloc.enginecache import OPSET
from photoloc.errors import ConfigError, DataError
from photoloc.geometry import pose_to_matrix, rotation_error_deg, translation_error
from photoloc.models import PoseRegressor, unit_quaternion

__all__ = [
    "PRECISIONS",
    "ENGINES",
    "AUTO_ORDER",
    "AUTO_ORDERS",
    "DEFAULT_SIZE",
    "export_onnx",
    "export_checkpoint",
    "Localizer",
    "localize_files",
    "prepare_images",
    "read_images",
    "pose_matrices",
    "ort_cpu_runs_bf16_conv",
    "INT8_FORMATS",
    "INT8_TOLERANCE",
    "NO_VNNI_INT8_FORMAT",
    "Int8Refused",
    "choose_int8_format",
    "pose_deviation",
    "within_tolerance",
]

# "auto" tries the engines fastest first and keeps the first that passes the accuracy check ("eager", the
# reference, always passes). The orders are the batch-1 latencies measured by benchmarks/bench_inference.py
# (figures in benchmarks/results/inference.md); ResNet-18/34 and GoogLeNet (not measured) use ResNet-50's order.
AUTO_ORDER = ("compile", "onnx-int8", "bf16", "onnx", "eager")
AUTO_ORDERS = {"efficientnet_lite0": ("onnx-int8", "compile", "onnx", "bf16", "eager")}
# Engines "auto" builds only after engine "bf16" passed its check (see Localizer._choose).
_GATED_ON_BF16 = ("compile", "onnx-int8")
DEFAULT_SIZE = (240, 320)
_BF16_REFUSAL = ("precision 'bf16': ONNX Runtime's CPU execution provider (onnxruntime {version}) has no bfloat16 "
                 "kernels for Conv, Gemm, MatMul, Add, Relu or pooling (sessions fail with NOT_IMPLEMENTED), so a "
                 "bf16 ONNX model would not run on CPU. Use precision 'int8' (or 'fp32') for ONNX, or the torch "
                 "engines 'bf16' / 'compile' of photoloc.export.Localizer for bf16 on CPU")


# --- images ----------------------------------------------------------------------------------------------
def read_images(paths: Iterable[str | os.PathLike]) -> list[np.ndarray]:
    """Read image files -> list of HxWx3 uint8 RGB arrays with photoloc.data.images.read_color (the training
    reader's rules). DataError naming the first file that cannot be read (all bad files listed if several)."""
    paths = list(paths)
    good, bad = read_colors(paths)
    if len(bad) == 1:
        raise bad[0][1]
    if bad:
        raise DataError(f"{len(bad)} of {len(paths)} images cannot be read: " + "; ".join(str(e) for _, e in bad))
    return [image for _, image in good]


def _resize(x: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Bx3xhxw float -> Bx3xHxW, bilinear with antialiasing (as PIL's BILINEAR resize), clamped to [0, 1]."""
    if x.shape[-2:] == (height, width):
        return x
    return F.interpolate(x, size=(height, width), mode="bilinear", antialias=True, align_corners=False).clamp_(0, 1)


def prepare_images(images: Any, height: int, width: int) -> torch.Tensor:
    """Images -> Bx3xHxW float32 RGB in [0, 1] at (height, width), contiguous, on the CPU.

    Accepts a Bx3xhxw (or 3xhxw) float tensor in [0, 1] or uint8 tensor, a BxHxWx3 uint8 array, or a list of
    HxWx3 uint8 arrays (or PIL images / 3xhxw float tensors). Other sizes are resized, aspect ratio not kept, as
    the training frames were: uint8 arrays with photoloc.data.sevenscenes.resize_image (PIL bilinear), tensors
    with antialiased bilinear interpolation. DataError for a wrong shape, dtype, NaN or range."""
    if isinstance(images, torch.Tensor):
        x = images.detach().cpu()
        if x.ndim == 3:
            x = x.unsqueeze(0)
        if x.ndim != 4 or x.shape[1] != 3 or x.shape[0] == 0:
            raise DataError(f"images: expected a Bx3xHxW tensor, got shape {tuple(images.shape)}")
        if x.dtype == torch.uint8:
            x = x.float() / 255.0
        elif not x.is_floating_point():
            raise DataError(f"images: expected a float tensor in [0, 1] or uint8, got {x.dtype}")
        x = x.float()
        if not torch.isfinite(x).all():
            raise DataError("images: tensor contains NaN or infinite values")
        lo, hi = float(x.min()), float(x.max())
        if lo < -1e-3 or hi > 1 + 1e-3:
            raise DataError(f"images: values must be RGB in [0, 1], got range [{lo:.3g}, {hi:.3g}]"
                            + (" (0-255 scale? divide by 255)" if hi > 1.5 else ""))
        return _resize(x.clamp(0, 1), height, width).contiguous()
    if isinstance(images, np.ndarray) and images.ndim in (3, 4):
        images = [images] if images.ndim == 3 else list(images)  # HxWx3 or BxHxWx3
    if not isinstance(images, (list, tuple)) or len(images) == 0:
        raise DataError(f"images: expected a Bx3xHxW tensor or a non-empty list of HxWx3 uint8 arrays, "
                        f"got {type(images).__name__}")
    batch = []
    for i, im in enumerate(images):
        if isinstance(im, torch.Tensor):
            batch.append(prepare_images(im, height, width))
            continue
        if isinstance(im, Image.Image):
            im = np.asarray(im.convert("RGB"))
        if not isinstance(im, np.ndarray) or im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
            desc = f"array {im.dtype} {im.shape}" if isinstance(im, np.ndarray) else type(im).__name__
            raise DataError(f"images[{i}]: expected an HxWx3 uint8 RGB array, got {desc}")
        # uint8 images are resized exactly as the training frames were (PIL bilinear, antialiased, uint8)
        im = resize_image(np.ascontiguousarray(im), width, height)
        batch.append(torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1).unsqueeze(0).float() / 255.0)
    return torch.cat(batch).contiguous()


# --- pose helpers --------------------------------------------------------------------------------------
def pose_matrices(positions: torch.Tensor, quaternions: torch.Tensor) -> np.ndarray:
    """Bx3 positions (metres) and Bx4 w-first quaternions -> Bx4x4 float64 camera-to-world matrices."""
    return pose_to_matrix(torch.as_tensor(positions, dtype=torch.float64),
                          torch.as_tensor(quaternions, dtype=torch.float64)).numpy()


# --- modules used by the engines -----------------------------------------------------------------------
class _DeployModule(nn.Module):
    """PoseRegressor -> (position Bx3, unit quaternion Bx4 with w >= 0): what export and the engines return."""

    def __init__(self, model: PoseRegressor):
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        position, quaternion = self.model(images)
        return position, unit_quaternion(quaternion)


class _Bf16TrunkModule(nn.Module):
    """The trunk in bfloat16 and channels_last, the rest in float32: normalisation (fp32) -> cast -> trunk (bf16)
    -> global average pool (fp32) -> FC head (fp32). The head stays fp32 because a bf16 output has only 8
    significant bits: 2^-8 of a 3 m position is ~1 cm."""

    def __init__(self, model: PoseRegressor):
        super().__init__()
        self.model = copy.deepcopy(model).eval()
        self.model.backbone.to(dtype=torch.bfloat16, memory_format=torch.channels_last)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.model.normalize(images).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
        features = torch.flatten(self.model.pool(self.model.backbone(x).float()), 1)
        position, quaternion = self.model.head(features)
        return position, unit_quaternion(quaternion)


def _check_model(model: Any) -> PoseRegressor:
    if not isinstance(model, PoseRegressor):
        raise ConfigError(f"expected a photoloc.models.PoseRegressor, got {type(model).__name__}")
    return model


def _resolve_size(model: PoseRegressor, height: int | None, width: int | None) -> tuple[int, int]:
    default = model.input_size or DEFAULT_SIZE
    h = default[0] if height is None else height
    w = default[1] if width is None else width
    if not (isinstance(h, int) and isinstance(w, int) and h >= 32 and w >= 32):
        raise ConfigError(f"height/width: must be integers >= 32, got {h!r} x {w!r}")
    return h, w


# --- ONNX ----------------------------------------------------------------------------------------------
def ort_cpu_runs_bf16_conv() -> bool:
    """Whether this onnxruntime's CPU execution provider can run a bfloat16 Conv (opset 22). False for 1.32."""
    import onnxruntime as ort
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Conv", ["x", "w"], ["y"])], "bf16_probe",
        [helper.make_tensor_value_info("x", TensorProto.BFLOAT16, [1, 1, 4, 4]),
         helper.make_tensor_value_info("w", TensorProto.BFLOAT16, [1, 1, 3, 3])],
        [helper.make_tensor_value_info("y", TensorProto.BFLOAT16, None)])
    probe = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 22)])
    try:
        ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    except Exception:  # NOT_IMPLEMENTED: no kernel
        return False
    return True


def _torch_to_onnx(module: nn.Module, path: Path, height: int, width: int, opset: int,
                   outputs: tuple[str, ...] = ("position", "quaternion")) -> None:
    """Trace `module` (images Bx3xHxW -> `outputs`) to ONNX at `path` (dynamic batch). The TorchScript exporter:
    5 s instead of 69 s with the dynamo exporter for Lite0 on a 2-core Xeon (outputs equal within 1e-6); dynamo
    where it is gone."""
    import contextlib
    import io

    dummy = torch.rand(2, 3, height, width)
    names = {"input_names": ["images"], "output_names": list(outputs), "opset_version": opset}
    # Both exporters warn (deprecation, shape notes) and dynamo reports its progress on stdout: keep them quiet.
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        try:
            torch.onnx.export(module.eval(), (dummy,), str(path), dynamic_axes={"images": {0: "batch"}},
                              dynamo=False, **names)
            return
        except (TypeError, RuntimeError, NotImplementedError):  # a torch without the TorchScript exporter
            pass
        batch = torch.export.Dim("batch", min=1, max=4096)
        program = torch.onnx.export(module.eval(), (dummy,), dynamic_shapes={"images": {0: batch}}, dynamo=True,
                                    verbose=False, **names)
    program.save(str(path))


class _CalibrationReader:
    """onnxruntime.quantization CalibrationDataReader over Nx3xHxW images, one image per call."""

    def __init__(self, images: torch.Tensor):
        self._images = images.numpy()
        self._next = 0

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self._next >= len(self._images):
            return None
        self._next += 1
        return {"images": self._images[self._next - 1:self._next]}

    def rewind(self) -> None:
        self._next = 0


#: ONNX Runtime static int8 formats: (activation type, weight type, reduce_range = 7-bit weights). "u8s8" is
#: ONNX Runtime's x86 default; its kernels sum pairs of u8 x s8 products in 16 bits (VPMADDUBSW), which saturates
#: on x86-64 CPUs without VNNI/AMX. "u8s8-reduce" keeps the pair sums in range; "u8u8" takes another kernel.
INT8_FORMATS = {"u8s8": ("QUInt8", "QInt8", False), "u8s8-reduce": ("QUInt8", "QInt8", True),
                "u8u8": ("QUInt8", "QUInt8", False), "s8s8": ("QInt8", "QInt8", False)}
#: the int8 format used where the CPU has no VNNI: 7-bit weights keep VPMADDUBSW's pair sums in range, in the
#: same fast kernels (u8u8 was as far from fp32 and ~8x slower: benchmarks/results/int8_formats_avx512_novnni_*.md)
NO_VNNI_INT8_FORMAT = "u8s8-reduce"
#: the build-time check of an int8 model: every calibration frame's pose within this of fp32 (metres, degrees)
INT8_TOLERANCE = (0.01, 0.5)


class Int8Refused(ConfigError):
    """An int8 model whose poses on its calibration frames deviate from fp32 beyond the tolerance here.
    `check` holds the measurement (see `pose_deviation`, plus "format", "cpu", "vnni")."""

    def __init__(self, message: str, check: dict[str, Any]):
        self.check = check
        super().__init__(message)


def choose_int8_format(features: CpuFeatures | None = None) -> str:
    """The int8 format for this CPU (photoloc.cpu.cpu_features()): "u8s8" with VNNI or AMX (no saturation),
    else NO_VNNI_INT8_FORMAT."""
    features = features or cpu_features()
    return "u8s8" if features.vnni else NO_VNNI_INT8_FORMAT


def pose_deviation(position: torch.Tensor, quaternion: torch.Tensor, ref_position: torch.Tensor,
                   ref_quaternion: torch.Tensor) -> dict[str, float]:
    """Per-frame difference of Bx3 positions (m) / Bx4 quaternions from a reference: {"max_position_diff_m",
    "p99_position_diff_m", "median_position_diff_m", and the same for "rotation_diff_deg"}."""
    dpos = translation_error(position.double(), ref_position.double())
    drot = rotation_error_deg(quaternion.double(), ref_quaternion.double())
    out = {}
    for name, d in (("position_diff_m", dpos), ("rotation_diff_deg", drot)):
        out[f"max_{name}"] = float(d.max())
        out[f"p99_{name}"] = float(torch.quantile(d, 0.99))
        out[f"median_{name}"] = float(d.median())
    return out


def within_tolerance(deviation: dict[str, float], position_m: float, rotation_deg: float) -> bool:
    """Whether every frame of a `pose_deviation` is within position_m (metres) and rotation_deg (degrees)."""
    return deviation["max_position_diff_m"] <= position_m and deviation["max_rotation_diff_deg"] <= rotation_deg


def _quantize_int8(src: Path, dst: Path, calibration: torch.Tensor, workdir: Path, fmt: str = "u8s8") -> None:
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    activation, weight, reduce_range = INT8_FORMATS[fmt]
    pre = workdir / "preprocessed.onnx"
    quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
    graph = onnx.load(str(pre)).graph
    # The FC head (the first Gemm/MatMul and every node after it, the quaternion normalisation included) stays
    # fp32: it costs ~0.03 % of the network, and quantised it would put the metre-scale position on a grid of
    # (range / 255) ~ 1 cm steps and the unit quaternion off unit norm.
    consumers: dict[str, list[Any]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    stack = [n for n in graph.node if n.op_type in ("Gemm", "MatMul")]
    exclude: set[str] = set()
    while stack:
        node = stack.pop()
        if node.name in exclude:
            continue
        exclude.add(node.name)
        for out in node.output:
            stack.extend(consumers.get(out, []))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        quantize_static(str(pre), str(dst), _CalibrationReader(calibration), quant_format=QuantFormat.QDQ,
                        per_channel=True, reduce_range=reduce_range, activation_type=getattr(QuantType, activation),
                        weight_type=getattr(QuantType, weight), nodes_to_exclude=sorted(exclude),
                        calibrate_method=CalibrationMethod.MinMax)


def _ort_session(path: str | os.PathLike | bytes, threads: int | None = None) -> Any:
    """An ONNX Runtime CPU session (photoloc.enginecache.ort_session), torch's thread count by default."""
    from photoloc.enginecache import ort_session

    return ort_session(path, threads or torch.get_num_threads())


def _check_int8(module: nn.Module, int8: Path, calibration: torch.Tensor, fmt: str,
                tolerance: tuple[float, float] | None) -> dict[str, Any]:
    """Run the int8 model and the fp32 `module` on the calibration frames; the deviation (`pose_deviation`) with
    the format and CPU, or Int8Refused when a frame is beyond `tolerance` (m, deg; None: measure only)."""
    session = _ort_session(int8)
    with torch.inference_mode():
        ref_pos, ref_quat = module(calibration)
    pos, quat = session.run(["position", "quaternion"], {"images": calibration.numpy()})
    features = cpu_features()
    check: dict[str, Any] = {"format": fmt, "frames": len(calibration), "cpu": features.model,
                             "vnni": features.vnni, "tolerance": None if tolerance is None else list(tolerance),
                             **pose_deviation(torch.from_numpy(pos), torch.from_numpy(quat), ref_pos, ref_quat)}
    if tolerance is not None:
        check["within_tolerance"] = within_tolerance(check, *tolerance)
        if not check["within_tolerance"]:
            cause = ("this CPU has int8 VNNI, so the deviation is this model's own sensitivity to 8-bit "
                     "activations" if features.vnni else
                     "this CPU has no int8 VNNI (avx512_vnni / avx_vnni / amx_int8), whose kernels ONNX Runtime's "
                     "int8 needs to be exact")
            raise Int8Refused(
                f"int8 refused: the {fmt} int8 model's poses deviate from fp32 by up to "
                f"{1e3 * check['max_position_diff_m']:.1f} mm / {check['max_rotation_diff_deg']:.2f} deg (p99 "
                f"{1e3 * check['p99_position_diff_m']:.1f} mm / {check['p99_rotation_diff_deg']:.2f} deg) on its "
                f"{len(calibration)} calibration frames, beyond the tolerance {1e3 * tolerance[0]:g} mm / "
                f"{tolerance[1]:g} deg; {features.model}: {cause}. Use engine 'onnx' (ONNX Runtime fp32, the "
                f"same poses as eager) or precision 'fp32' instead", check)
    return check


def export_onnx(model: PoseRegressor, path: str | os.PathLike, height: int | None = None, width: int | None = None,
                precision: str = "fp32", calibration_images: Any = None, opset: int = OPSET,
                int8_format: str | None = None,
                int8_tolerance: tuple[float, float] | None = INT8_TOLERANCE) -> Path:
    """Export `model` to ONNX at `path` and return the path.

    Input ``images`` Bx3xHxW float32 RGB in [0, 1] (dynamic batch, fixed H x W: the given size, else the model's
    input_size, else 240x320); outputs ``position`` Bx3 (metres) and ``quaternion`` Bx4 (unit, w-first, w >= 0),
    camera-to-world. precision "fp32", or "int8" (static QDQ, per-channel weights; needs `calibration_images`:
    a Nx3xHxW tensor in [0, 1] or a list of HxWx3 uint8 arrays, e.g. ~16-64 training images). "bf16" raises
    ConfigError (no bf16 kernels in ONNX Runtime's CPU provider). int8: `int8_format` one of INT8_FORMATS
    (default: `choose_int8_format()` for this CPU); the exported model is run on the calibration frames here and
    refused (Int8Refused, nothing written) when a frame's pose is more than `int8_tolerance` (metres, degrees;
    None: measure only) from fp32. The model's config, size and precision (and for int8 the format and that
    check, JSON) are stored in the ONNX metadata (keys photoloc_model_config, photoloc_input_size,
    photoloc_precision, photoloc_int8_format, photoloc_int8_check)."""
    import onnx

    model = _check_model(model)
    if precision not in PRECISIONS:
        raise ConfigError(f"precision: unknown {precision!r}; choose one of {', '.join(PRECISIONS)}")
    if precision == "bf16":
        import onnxruntime

        raise ConfigError(_BF16_REFUSAL.format(version=onnxruntime.__version__))
    if not (isinstance(opset, int) and opset >= 17):
        raise ConfigError(f"opset: must be >= 17, got {opset!r}")
    h, w = _resolve_size(model, height, width)
    calibration = None
    if precision == "int8":
        int8_format = int8_format or choose_int8_format()
        if int8_format not in INT8_FORMATS:
            raise ConfigError(f"int8_format: unknown {int8_format!r}; choose one of {', '.join(INT8_FORMATS)}")
        if calibration_images is None:
            raise ConfigError("precision 'int8' needs calibration_images (a few dozen representative images, "
                              "e.g. from the training split) to calibrate the activation ranges")
        calibration = prepare_images(calibration_images, h, w)
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory; give the .onnx file to write")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"cannot create the output folder ({exc.strerror or exc})", exc.filename or path.parent) \
            from None
    # fail before the (slow) export when the weights alone (4 bytes each in fp32, 1 in int8) cannot fit
    weights = sum(t.numel() for t in list(model.parameters()) + list(model.buffers()))
    require_free(path.parent, weights * (1 if precision == "int8" else 4), f"the ONNX model {path.name}")
    module = _DeployModule(copy.deepcopy(model).float().cpu().eval())
    try:
        with tempfile.TemporaryDirectory(prefix="photoloc-onnx-") as tmp:
            fp32 = Path(tmp) / "fp32.onnx"
            _torch_to_onnx(module, fp32, h, w, opset)
            result, check = fp32, None
            if precision == "int8":
                result = Path(tmp) / "int8.onnx"
                _quantize_int8(fp32, result, calibration, Path(tmp), int8_format)
                check = _check_int8(module, result, calibration, int8_format, int8_tolerance)
            proto = onnx.load(str(result))
    except OSError as exc:  # the temporary folder (TMPDIR) is full or unwritable
        where = Path(tempfile.gettempdir())
        if is_disk_full(exc):
            raise space_error(where, 2 * weights * 4, "the temporary ONNX files (set TMPDIR elsewhere)") from None
        raise DataError(f"cannot write temporary ONNX files ({exc.strerror or exc})", where) from None
    meta = {"photoloc_model_config": json.dumps(model.config()), "photoloc_input_size": json.dumps([h, w]),
            "photoloc_precision": precision}
    if check is not None:
        meta.update(photoloc_int8_format=int8_format, photoloc_int8_check=json.dumps(check))
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    write_files_atomic({path: proto.SerializeToString()}, f"the ONNX model {path.name}")  # no half-file
    return path


def export_checkpoint(checkpoint: str | os.PathLike, out: str | os.PathLike, precision: str = "fp32",
                      height: int | None = None, width: int | None = None,
                      calibration_paths: Sequence[str | os.PathLike] | None = None, int8_format: str | None = None,
                      int8_tolerance: tuple[float, float] | None = INT8_TOLERANCE) -> Path:
    """``photoloc export``: checkpoint file -> ONNX file (see `export_onnx`); int8 calibrates on the image files
    `calibration_paths`."""
    model = Checkpoint.read(checkpoint).build_model()
    calibration = read_images(calibration_paths) if calibration_paths else None
    return export_onnx(model, out, height, width, precision, calibration, int8_format=int8_format,
                       int8_tolerance=int8_tolerance)


# --- engines ---------------------------------------------------------------------------------------------
Runner = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def _eager_runner(model: PoseRegressor) -> Runner:
    module = _DeployModule(model).eval()

    def run(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.inference_mode():
            return module(x)
    return run


def _bf16_runner(model: PoseRegressor) -> Runner:
    module = _Bf16TrunkModule(model).eval()

    def run(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.inference_mode():
            return module(x)
    return run


def _compile_runner(model: PoseRegressor) -> Runner:
    """torch.compile (inductor) of the bf16-trunk module with freezing: weights become constants, BatchNorm is
    folded into the convolutions and oneDNN (AMX bf16 here) convolution weights are pre-packed. One compilation
    per new batch size (~10-30 s on 2 cores; cached on disk by inductor afterwards)."""
    from torch._inductor import config as inductor_config

    module = _Bf16TrunkModule(model).eval()
    compiled = torch.compile(module, dynamic=False)

    def run(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # Freezing must be on in inductor's config when a batch size compiles (the first call of each):
        # torch.compile(options={"freezing": True}) does not turn it on (measured: 23 ms vs 14 ms, ResNet-50
        # batch 1), so the config is patched around every call, leaving the global setting alone.
        with torch.inference_mode(), inductor_config.patch(freezing=True):
            return compiled(x)
    return run


def _onnx_runner(model: PoseRegressor, height: int, width: int, precision: str, calibration: Any,
                 threads: int | None, int8_format: str | None = None,
                 int8_tolerance: tuple[float, float] | None = INT8_TOLERANCE) -> tuple[Runner, dict | None]:
    """ONNX Runtime runner of `model` and, for int8, its build-time check (see export_onnx)."""
    from photoloc import enginecache

    if precision == "int8":
        int8_format = int8_format or choose_int8_format()
        calibration = None if calibration is None else prepare_images(calibration, height, width)
    key = {"engine": "onnx", "model": enginecache.model_digest(model), "precision": precision, "size": [height, width],
           "opset": OPSET, "int8_format": int8_format if precision == "int8" else None,
           "int8_tolerance": int8_tolerance if precision == "int8" else None,
           "calibration": enginecache.tensor_digest(calibration) if precision == "int8" else None}
    session, _ = enginecache.cached_build(  # built once per model and settings (photoloc.enginecache)
        key, lambda path: export_onnx(model, path, height, width, precision, calibration, int8_format=int8_format,
                                      int8_tolerance=int8_tolerance),
        lambda path: _ort_session(path, threads), refusal=Int8Refused)
    meta = session.get_modelmeta().custom_metadata_map
    check = json.loads(meta["photoloc_int8_check"]) if "photoloc_int8_check" in meta else None

    def run(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        position, quaternion = session.run(["position", "quaternion"], {"images": x.numpy()})
        return torch.from_numpy(position), torch.from_numpy(quaternion)
    return run, check


class _FeaturesModule(nn.Module):
    """A PoseRegressor's pooled trunk features (its `features`), the global descriptor of photoloc.maploc."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.model.features(images).float()


def features_digest(model: nn.Module) -> str:
    """SHA-256 of what `model.features` computes (the key of its engine, photoloc.enginecache): a PoseRegressor's
    backbone name, input normalisation and trunk weights (backbone.*), not its regression head (fc, fc_position,
    fc_quaternion), which `features` never uses and which a fresh ImageNet regressor draws at random. Any
    other module: its whole state dict."""
    from photoloc import enginecache

    if not isinstance(model, PoseRegressor):
        return enginecache.model_digest(model)
    config = {"backbone": model.backbone_name, "mean": model.mean.flatten().tolist(),
              "std": model.std.flatten().tolist()}
    return enginecache.model_digest(model, prefixes=("backbone.",), config=config)


def features_runner(model: nn.Module, height: int, width: int, threads: int | None = None,
                    alias: dict[str, Any] | None = None) -> Callable[[torch.Tensor | np.ndarray], np.ndarray]:
    """An ONNX Runtime fp32 runner of `model.features` (a PoseRegressor's trunk + pooling) at height x width:
    prepared images Bx3xHxW (tensor or float32 array) -> BxC float32 (not normalised). 3.7x faster than eager
    torch for Lite0 at 320x240 on one thread, equal within 1e-6 (docs/maploc.md); exported once per trunk and size
    (photoloc.enginecache, keyed by features_digest; `alias`: a key that finds the entry without the model)."""
    from photoloc import enginecache

    key = {"engine": "onnx-features", "model": features_digest(model), "size": [height, width], "opset": OPSET}
    session, hit = enginecache.cached_build(
        key, lambda path: _torch_to_onnx(_FeaturesModule(model).eval(), path, height, width, OPSET, ("features",)),
        lambda path: _ort_session(path, threads), alias=alias)

    def run(x: torch.Tensor | np.ndarray) -> np.ndarray:
        return session.run(["features"], {"images": x.numpy() if isinstance(x, torch.Tensor) else x})[0]
    run.cache_hit = hit  # whether the engine came from the cache (it was not exported)
    return run


class Localizer:
    """Images -> camera-to-world poses with a chosen inference engine.

    Args:
        model_or_checkpoint: a PoseRegressor or the path of a checkpoint (read with photoloc.checkpoint.Checkpoint).
        engine: one of ENGINES. "eager": torch fp32 (the reference). "bf16": torch, trunk in bfloat16 +
            channels_last, head fp32. "compile": that module through torch.compile with freezing (compiles on
            the first call of each batch size). "onnx" / "onnx-int8": ONNX Runtime CPU, fp32 / static int8 QDQ
            (needs calibration images; the int8 format is chosen for this CPU and the model is checked against
            fp32 on the calibration frames when built: Int8Refused beyond int8_tolerance, see export_onnx).
            "auto": the first of `candidates` (fastest first for the backbone) whose poses on the calibration
            batch are within position_tol_m and rotation_tol_deg of eager fp32 on every frame (the max, and so
            the p99, of the per-frame deviation); "bf16" and "compile" only on a CPU with native bf16
            (photoloc.cpu: AMX or AVX512-BF16; elsewhere bf16 is emulated and slower than fp32); "compile" and
            "onnx-int8" are only built if the bf16 trunk passes (see _choose).
        height, width: network input size (default: the model's input_size, else 240x320); inputs of other
            sizes are resized.
        calibration_images: images (as for __call__) for int8 calibration and the "auto" check; without them
            "auto" checks on the first batch it is called with, and skips "onnx-int8".
        position_tol_m, rotation_tol_deg: the "auto" accuracy check. The defaults (1 mm, 0.05 deg) make the
            check sufficient for the benchmark target: if every frame's pose moves by at most d, every frame's
            error moves by at most d (triangle inequality), and so does the median error.
        threads: ONNX Runtime intra-op threads (default: torch.get_num_threads()).
        candidates: the engines "auto" may pick, in order (default: AUTO_ORDERS[backbone], else AUTO_ORDER);
            if none passes it uses eager.
        int8_format, int8_tolerance: for "onnx-int8", see export_onnx (default: this CPU's format, INT8_TOLERANCE).

    __call__(images) -> (positions Bx3 float32 metres, quaternions Bx4 float32 unit w-first w >= 0).
    After the engine is chosen, `engine` names it, `auto_report` holds the "auto" measurements and
    `int8_check` the build-time check of an int8 engine (None otherwise).
    """

    def __init__(self, model_or_checkpoint: PoseRegressor | str | os.PathLike, engine: str = "auto",
                 height: int | None = None, width: int | None = None, calibration_images: Any = None,
                 position_tol_m: float = 1e-3, rotation_tol_deg: float = 0.05, threads: int | None = None,
                 candidates: Sequence[str] | None = None, int8_format: str | None = None,
                 int8_tolerance: tuple[float, float] | None = INT8_TOLERANCE):
        if engine not in ENGINES:
            raise ConfigError(f"engine: unknown {engine!r}; choose one of {', '.join(ENGINES)}")
        if isinstance(model_or_checkpoint, (str, os.PathLike)):
            model = Checkpoint.read(model_or_checkpoint).build_model()
        else:
            model = _check_model(model_or_checkpoint)
        if candidates is None:
            candidates = AUTO_ORDERS.get(model.backbone_name, AUTO_ORDER)
        bad = [c for c in candidates if c not in ENGINES or c == "auto"]
        if bad or not candidates:
            raise ConfigError(f"candidates: must be a non-empty list of {', '.join(ENGINES[1:])}, "
                              f"got {list(candidates)}")
        self.candidates = tuple(candidates)
        self.model = model.float().cpu().eval()
        self.height, self.width = _resolve_size(self.model, height, width)
        self.requested_engine = engine
        self.position_tol_m = float(position_tol_m)
        self.rotation_tol_deg = float(rotation_tol_deg)
        self.threads = threads
        self.int8_format, self.int8_tolerance = int8_format, int8_tolerance
        self.calibration = (None if calibration_images is None
                            else prepare_images(calibration_images, self.height, self.width))
        self.auto_report: list[dict[str, Any]] = []
        self.int8_check: dict[str, Any] | None = None
        self.engine: str | None = None
        self._run: Runner | None = None
        if engine == "onnx-int8" and self.calibration is None:
            raise ConfigError("engine 'onnx-int8' needs calibration_images (representative images, e.g. a few "
                              "dozen from the training split)")
        if engine != "auto":
            self._run = self._build(engine)
            self.engine = engine
        elif self.calibration is not None:
            self._choose(self.calibration)

    def _build(self, engine: str) -> Runner:
        if engine == "eager":
            return _eager_runner(self.model)
        if engine == "bf16":
            return _bf16_runner(self.model)
        if engine == "compile":
            return _compile_runner(self.model)
        if engine in ("onnx", "onnx-int8"):
            run, check = _onnx_runner(self.model, self.height, self.width, "int8" if engine == "onnx-int8" else "fp32",
                                      self.calibration, self.threads, self.int8_format, self.int8_tolerance)
            self.int8_check = check or self.int8_check
            return run
        raise ConfigError(f"engine: unknown {engine!r}")  # pragma: no cover - checked in __init__

    def _choose(self, batch: torch.Tensor) -> None:
        """Pick the first candidate within tolerance of eager fp32 on every frame of `batch`; record every
        measurement (`pose_deviation` of each engine built, "accepted", or "skipped" with the reason).

        bf16 on a CPU without native bf16: the bf16 trunk is still measured (for the gate below) but not
        accepted, and "compile" is skipped. Cheap gate: "compile" runs the same bf16 arithmetic as "bf16", and
        "onnx-int8" (8-bit activations) was less accurate than bf16 on every model the benchmark measured, so
        both are built (tens of seconds) only if the eager bf16 trunk (built in well under a second) is within
        the tolerance. An int8 model refused by its build-time check is skipped with the refusal."""
        reference = _eager_runner(self.model)
        ref_pos, ref_quat = reference(batch)
        measured: dict[str, tuple[Runner | None, dict[str, Any]]] = {}
        features = cpu_features()
        no_bf16 = (f"no native bf16 on this CPU ({features.model}: no amx_bf16 / avx512_bf16), where bf16 is "
                   "emulated and slower than fp32")

        def measure(candidate: str) -> tuple[Runner | None, dict[str, Any]]:
            if candidate in measured:
                return measured[candidate]
            if candidate == "eager":
                result: tuple[Runner | None, dict[str, Any]] = (reference, {
                    "engine": "eager", **pose_deviation(ref_pos, ref_quat, ref_pos, ref_quat), "accepted": True})
            elif candidate == "onnx-int8" and self.calibration is None:
                result = (None, {"engine": candidate, "skipped": "no calibration_images"})
            elif candidate == "compile" and not features.native_bf16:
                result = (None, {"engine": candidate, "skipped": no_bf16})
            elif candidate in _GATED_ON_BF16 and not measure("bf16")[1].get("within_tolerance", False):
                result = (None, {"engine": candidate, "skipped": "engine 'bf16' was outside the tolerance"})
            else:
                try:
                    run = self._build(candidate)
                    pos, quat = run(batch)
                except Exception as exc:  # an engine that cannot be built (or is refused) here is skipped
                    result = (None, {"engine": candidate, "skipped": f"{type(exc).__name__}: {exc}"[:600]})
                else:
                    report = {"engine": candidate, **pose_deviation(pos, quat, ref_pos, ref_quat)}
                    report["within_tolerance"] = within_tolerance(report, self.position_tol_m, self.rotation_tol_deg)
                    report["accepted"] = report["within_tolerance"] and (candidate != "bf16" or features.native_bf16)
                    if candidate == "bf16" and not features.native_bf16:
                        report["skipped"] = no_bf16
                    result = (run if report["accepted"] else None, report)
            measured[candidate] = result
            self.auto_report.append(result[1])
            return result

        for candidate in self.candidates:
            run, report = measure(candidate)
            if run is not None:
                self.engine, self._run = candidate, run
                return
        self.engine, self._run = "eager", reference

    def __call__(self, images: Any) -> tuple[torch.Tensor, torch.Tensor]:
        x = prepare_images(images, self.height, self.width)
        if self._run is None:
            self._choose(x)
        assert self._run is not None
        position, quaternion = self._run(x)
        return position.float(), quaternion.float()


def localize_files(model_or_checkpoint: PoseRegressor | str | os.PathLike, paths: Sequence[str | os.PathLike],
                   engine: str = "auto", height: int | None = None, width: int | None = None,
                   batch_size: int = 12, calibration_paths: Sequence[str | os.PathLike] | None = None,
                   skip_bad: bool = False) -> list[dict[str, Any]]:
    """``photoloc localize``: image files -> one JSON-able dict per image, in the order of `paths`: {"image",
    "position" [x, y, z] m, "quaternion" [w, x, y, z] (unit, w >= 0), "pose" 4x4 camera-to-world, "engine"}.

    A file that cannot be read (photoloc.data.images.read_color's rules) raises DataError naming it, or with
    skip_bad=True gives {"image", "error"} (the message) and the good images are still localised; the model is
    not loaded when no image is good. A non-finite pose from the model is such an error too."""
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ConfigError(f"batch_size: must be an integer >= 1, got {batch_size!r}")
    calibration = read_images(calibration_paths) if calibration_paths else None
    paths = list(paths)
    results: list[dict[str, Any]] = []
    localizer: Localizer | None = None
    for start in range(0, len(paths), batch_size):
        chunk = paths[start:start + batch_size]
        good, bad = read_colors(chunk)
        if bad and not skip_bad:
            raise bad[0][1]
        rows: dict[int, dict[str, Any]] = {i: {"image": str(chunk[i]), "error": str(exc)} for i, exc in bad}
        if good:
            if localizer is None:
                localizer = Localizer(model_or_checkpoint, engine, height, width, calibration)
            positions, quaternions = localizer([image for _, image in good])
            poses = pose_matrices(positions, quaternions)
            finite = np.isfinite(poses).all(axis=(1, 2))
            for (i, _), p, q, pose, ok in zip(good, positions.tolist(), quaternions.tolist(), poses.tolist(), finite):
                if not ok:  # a diverged model: no NaN pose printed as an answer
                    error = DataError("the model gave a non-finite pose (NaN or inf) for this image", chunk[i])
                    if not skip_bad:
                        raise error
                    rows[i] = {"image": str(chunk[i]), "error": str(error)}
                    continue
                rows[i] = {"image": str(chunk[i]), "position": p, "quaternion": q, "pose": pose,
                           "engine": localizer.engine}
        results.extend(rows[i] for i in range(len(chunk)))
    return results
