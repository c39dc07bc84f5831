"""Segmenter latency on this machine: the shipped FP16 ONNX model against the same graph in
FP32 (its peer here: FP16 is slower than FP32 on CPUs without FP16 arithmetic), median of
200 runs at the shipped input size, with ONNX Runtime's CPU provider."""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from firmware_app.estimation.segmenter import DEFAULT_MODEL, load_manifest


def fp32_copy(fp16_path: Path, out: Path) -> Path:
    """The same network with float32 weights (fp16 values widened), for a like-for-like peer."""
    import onnx
    from onnx import TensorProto, numpy_helper

    m = onnx.load(str(fp16_path))
    for init in m.graph.initializer:
        if init.data_type == TensorProto.FLOAT16:
            arr = numpy_helper.to_array(init).astype(np.float32)
            init.CopyFrom(numpy_helper.from_array(arr, init.name))
    for node in m.graph.node:
        if node.op_type == "Cast":
            for a in node.attribute:
                if a.name == "to" and a.i == TensorProto.FLOAT16:
                    a.i = TensorProto.FLOAT
        if node.op_type == "Constant":
            for a in node.attribute:
                if a.t.data_type == TensorProto.FLOAT16:
                    a.t.CopyFrom(
                        numpy_helper.from_array(numpy_helper.to_array(a.t).astype(np.float32))
                    )
    for vi in list(m.graph.value_info) + list(m.graph.input) + list(m.graph.output):
        t = vi.type.tensor_type
        if t.elem_type == TensorProto.FLOAT16:
            t.elem_type = TensorProto.FLOAT
    onnx.save(m, str(out))
    return out


def median_ms(path: Path, x: np.ndarray, input_name: str, runs: int, threads: int) -> float:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    for _ in range(10):
        s.run(None, {input_name: x})
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        s.run(None, {input_name: x})
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1000


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=str(DEFAULT_MODEL))
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    man = load_manifest(a.model)
    h, w = man["input_size"]
    x = np.random.default_rng(0).standard_normal((1, 3, h, w)).astype(np.float32)
    with tempfile.TemporaryDirectory() as d:
        f32 = fp32_copy(Path(a.model), Path(d) / "fp32.onnx")
        t16 = median_ms(Path(a.model), x, man["input_name"], a.runs, a.threads)
        t32 = median_ms(f32, x, man["input_name"], a.runs, a.threads)
    size_mb = Path(a.model).stat().st_size / 2**20
    print(
        f"segmenter {h}x{w}: FP16 {t16:.2f} ms, FP32 {t32:.2f} ms (median of {a.runs}); "
        f"FP16/FP32 ratio {t16 / t32:.2f}; model {size_mb:.1f} MiB"
    )
    print(
        json.dumps(
            {
                "segmenter_latency": {
                    "input_size": [h, w],
                    "fp16_ms_median": round(t16, 3),
                    "fp32_ms_median": round(t32, 3),
                    "ratio_fp16_to_fp32": round(t16 / t32, 3),
                    "model_mib": round(size_mb, 2),
                }
            }
        )
    )


if __name__ == "__main__":
    main()
