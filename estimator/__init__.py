"""Optimal-slip estimation: friction models, dataset, training, ONNX export, RLS baseline."""
