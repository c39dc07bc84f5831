"""Segmenter training and FP16 ONNX export."""
