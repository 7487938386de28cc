"""Training, evaluation and ONNX export of GMFlow (needs the ``train`` extra: torch, onnx)."""
