"""Segmenter training and FP16 ONNX export (issue 4)."""
