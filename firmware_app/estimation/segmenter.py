"""Sky segmenter runtime: the shipped FP16 ONNX ResNet-18, run through ONNX Runtime.

Everything the pre- and post-processing needs comes from the manifest beside the model
(input size, colour order, mean/std, resize method, output meaning), and the model's sha256
must match it. Providers are picked from what onnxruntime offers, TensorRT → CUDA → CPU
(with an FP16 TensorRT engine cache), or forced with SEG_PROVIDER. Frames that are too
dark, saturated or uniform are flagged invalid rather than guessed.

Inference takes longer than a control tick: on hardware it runs in the vision worker
thread (ONNX Runtime releases the GIL); in sim and replay it runs synchronously and its
result is released after a declared latency (docs/architecture.md, "The tick").
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_app.params import Param, ParamGroup
from skyline_common.manifest import ManifestError, read_manifest

MODEL_DIR = Path(__file__).resolve().parents[1] / "models"
DEFAULT_MODEL = MODEL_DIR / "skyseg_fp16.onnx"
PROVIDER_ORDER = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")

PARAMS = ParamGroup(
    "SEG_",
    [
        Param(
            "PROVIDER",
            int,
            0,
            range=(0, 3),
            units="",
            doc="0 auto (TensorRT, CUDA, CPU), 1 TensorRT, 2 CUDA, 3 CPU",
            reboot=True,
        ),
        Param("THREADS", int, 2, range=(1, 16), units="", doc="CPU intra-op threads", reboot=True),
        Param(
            "DARK",
            float,
            12.0,
            range=(0.0, 128.0),
            units="DN",
            doc="mean brightness below this: frame invalid (too dark)",
        ),
        Param(
            "SAT_FRAC",
            float,
            0.7,
            range=(0.0, 1.0),
            units="",
            doc="fraction of saturated pixels above this: frame invalid",
        ),
        Param(
            "MIN_STD",
            float,
            2.0,
            range=(0.0, 64.0),
            units="DN",
            doc="brightness std below this: frame invalid (uniform, e.g. lens covered)",
        ),
    ],
    name="SegmenterParams",
)


class SegmenterError(RuntimeError):
    pass


SegmenterParams = PARAMS.snapshot_class


@dataclass(frozen=True, slots=True)
class SkyMask:
    """Sky probability at the model's input size, and whether the frame could be judged."""

    prob: np.ndarray  # H×W float32 in [0, 1]
    valid: bool
    reason: str = ""


MANIFEST_KEYS = ("input_name", "output_name", "input_size", "mean", "std", "color")


def load_manifest(model_path: str | Path) -> dict:
    """The segmenter's manifest, with the keys the firmware needs to run the model;
    SegmenterError if it is missing, incomplete or does not match the model's bytes."""
    try:
        return read_manifest(model_path, MANIFEST_KEYS, what="segmenter model")
    except ManifestError as e:
        raise SegmenterError(str(e)) from None


def choose_providers(available: list[str], force: int = 0) -> list[str]:
    if force:
        want = PROVIDER_ORDER[force - 1]
        if want not in available:
            raise SegmenterError(f"{want} is not available (onnxruntime offers {available})")
        return [want] + (["CPUExecutionProvider"] if want != "CPUExecutionProvider" else [])
    return [p for p in PROVIDER_ORDER if p in available]


class Segmenter:
    def __init__(
        self,
        model_path: str | Path | None = None,
        params: SegmenterParams | None = None,
        available_providers: list[str] | None = None,
    ) -> None:
        import onnxruntime as ort

        self.params = params or SegmenterParams()
        self.model_path = Path(model_path if model_path is not None else DEFAULT_MODEL)
        self.manifest = load_manifest(self.model_path)
        avail = (
            available_providers
            if available_providers is not None
            else ort.get_available_providers()
        )
        providers = choose_providers(list(avail), self.params.provider)
        opts = []
        for p in providers:
            if p == "TensorrtExecutionProvider":
                # The FP16 engine is built once (minutes on a Jetson) and cached; the
                # systemd unit points SKYLINE_TRT_CACHE at a writable state directory.
                cache = os.environ.get("SKYLINE_TRT_CACHE") or str(
                    self.model_path.parent / "trt_cache"
                )
                opts.append(
                    {
                        "trt_fp16_enable": True,
                        "trt_engine_cache_enable": True,
                        "trt_engine_cache_path": cache,
                    }
                )
            else:
                opts.append({})
        so = ort.SessionOptions()
        so.intra_op_num_threads = self.params.threads
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(
            str(self.model_path), so, providers=providers, provider_options=opts
        )
        self.providers = self.session.get_providers()
        # A provider onnxruntime lists but cannot start (no GPU, no TensorRT libraries)
        # is dropped by onnxruntime itself: say which ones we asked for and did not get.
        self.requested = providers
        self.missing = [p for p in providers if p not in self.providers]
        m = self.manifest
        self.input_hw = tuple(int(v) for v in m["input_size"])
        self._mean = np.array(m["mean"], np.float32).reshape(1, 3, 1, 1)
        self._std = np.array(m["std"], np.float32).reshape(1, 3, 1, 1)
        self._scale = float(m.get("scale", 1.0 / 255.0))
        self._bgr = m["color"].upper() == "BGR"
        import cv2

        self._interp = getattr(cv2, m.get("resize", "INTER_AREA"), cv2.INTER_AREA)

    def check_frame(self, rgb: np.ndarray) -> str:
        """'' when the frame can be segmented, else why not."""
        if rgb is None or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.size == 0:
            return "not an RGB image"
        small = rgb[::4, ::4].astype(np.float32)
        lum = small.mean(axis=2)
        p = self.params
        if lum.mean() < p.dark:
            return "too dark"
        if (small.max(axis=2) >= 250).mean() > p.sat_frac:
            return "saturated"
        if lum.std() < p.min_std:
            return "uniform"
        return ""

    def preprocess(self, rgb: np.ndarray) -> np.ndarray:
        import cv2

        h, w = self.input_hw
        x = cv2.resize(rgb, (w, h), interpolation=self._interp)
        if self._bgr:
            x = x[..., ::-1]
        x = x.astype(np.float32).transpose(2, 0, 1)[None] * self._scale
        return np.ascontiguousarray((x - self._mean) / self._std, dtype=np.float32)

    def logits(self, rgb: np.ndarray) -> np.ndarray:
        out = self.session.run(
            [self.manifest["output_name"]], {self.manifest["input_name"]: self.preprocess(rgb)}
        )[0]
        return out[0, 0]

    def segment(self, frame) -> SkyMask:
        return self(frame.image)

    def __call__(self, rgb: np.ndarray) -> SkyMask:
        reason = self.check_frame(rgb)
        h, w = self.input_hw
        if reason:
            return SkyMask(np.full((h, w), 0.5, np.float32), False, reason)
        z = self.logits(rgb).astype(np.float32)
        prob = 1.0 / (1.0 + np.exp(-np.clip(z, -30, 30)))
        if not np.all(np.isfinite(prob)):
            return SkyMask(np.full((h, w), 0.5, np.float32), False, "non-finite output")
        return SkyMask(prob, True)


class OracleSegmenter:
    """Diagnosis only (`run --oracle-masks`, sim): the simulator's ground-truth sky mask of
    each frame instead of the network, so the cues can be judged apart from segmentation.
    `mask_source(t_ns)` returns the frame's boolean mask, or None if it has none."""

    providers = ["oracle"]

    def __init__(self, mask_source, params=None) -> None:
        self.mask_source = mask_source
        self.params = params

    def segment(self, frame) -> SkyMask:
        m = self.mask_source(frame.t_ns)
        if m is None:
            return SkyMask(np.full((2, 2), 0.5, np.float32), False, "no oracle mask")
        return SkyMask(np.asarray(m, np.float32), True)
