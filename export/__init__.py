"""ONNX bundles: export of the tokenizer, the trunk and each head as separate graphs, parity
verification against PyTorch, the manifest, and the bundle loader the server uses.

The exporter imports model; the loader (``export.bundle``) imports only onnxruntime, numpy and
model's torch-free config, so serving never pulls in training code.
"""
