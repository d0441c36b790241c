"""Optional speed-ups of a graph and what they cost in accuracy.

Two variants of a bundle graph, built on demand from its fp32 file:

- ``fused``: ONNX Runtime's transformer optimizer (``onnxruntime.transformers.optimizer``,
  model type ``bert``). On the trunk it fuses SkipLayerNormalization and BiasGelu; it does not
  recognise the attention subgraph the TorchScript exporter writes for SDPA, so no Attention
  op (see docs/export.md for the measured counts and timings).
- ``int8``: dynamic quantization (``quantize_dynamic``, int8 weights, activations quantized
  per call) of the fused graph's MatMuls.

Neither is in a default bundle; ``accuracy`` measures each (and the bf16 variant of
``export.compiled``) against the fp32 graph on the
realistic inputs of ``export.verify`` so a decision to ship one rests on numbers. int8 can be
added to a bundle (``pact export --int8``): the export measures its accuracy, records it in the
manifest and refuses when the embedding cosine falls below ``VARIANT_MIN_COSINE``.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import onnxruntime as ort

from export.bundle import Bundle, Graph, session_options
from export.spec import variant_file

VARIANTS = ("fp32", "fused", "int8", "bf16")
VARIANT_MIN_COSINE = 0.99  # lowest per-token embedding cosine vs fp32 an int8 or bf16 variant may ship with


def fuse(src: Path, dst: Path, num_heads: int, hidden_size: int) -> dict[str, int]:
    """Write the transformer-fused graph of ``src`` to ``dst``; returns the non-zero fused-op counts."""
    from onnxruntime.transformers.optimizer import optimize_model

    with contextlib.redirect_stdout(io.StringIO()):
        optimized = optimize_model(str(src), model_type="bert", num_heads=num_heads, hidden_size=hidden_size)
    optimized.save_model_to_file(str(dst))
    return {op: n for op, n in optimized.get_fused_operator_statistics().items() if n}


def quantize_int8(src: Path, dst: Path) -> None:
    """Dynamic int8 quantization of ``src``'s MatMul weights into ``dst``."""
    from onnx import TensorProto
    from onnxruntime.quantization import QuantType, quantize_dynamic

    # The fused ops (com.microsoft domain) defeat ONNX shape inference; their outputs are float.
    # reduce_range: 7-bit weights. On x86 without VNNI (AVX2, AVX-512F) ORT's u8s8 kernels sum
    # pairs of u8 x s8 products in int16 and saturate; with 8-bit weights the embedding cosine
    # of the test model fell to 0.92 on an AVX2-only EPYC. A bundle may be served on either kind.
    quantize_dynamic(
        str(src), str(dst), weight_type=QuantType.QInt8, reduce_range=True,
        extra_options={"DefaultTensorType": TensorProto.FLOAT},
    )  # fmt: skip


def variant_graph(bundle: Bundle, name: str, variant: str, threads: int = 1, workdir: Path | None = None) -> Graph:
    """A session for ``variant`` of graph ``name`` in ``bundle`` (files go to ``workdir``,
    default the bundle directory), with the loader's session options. ``bf16`` must already be
    there (``export.compiled.compile_graph``); the ONNX variants are built when missing."""
    graph = bundle.graphs[name]
    workdir = workdir or bundle.path
    cfg = bundle.config
    if variant == "fp32":
        return graph
    if variant == "bf16":  # compiled from the PyTorch module, not the ONNX graph: see exporter
        from export.compiled import CompiledGraph

        return CompiledGraph(graph.spec, workdir / variant_file(name, "bf16"), threads)
    fused = workdir / f"{name}.fused.onnx"
    if not fused.is_file():
        fuse(graph.path, fused, cfg.n_head, cfg.n_embd)
    path = fused
    if variant == "int8":
        path = workdir / variant_file(name, "int8")
        if not path.is_file():
            quantize_int8(fused, path)
    elif variant != "fused":
        raise ValueError(f"unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
    session = ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])
    return Graph(graph.spec, session, path)


def cosine_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cosine similarity of matching rows (last axis) of ``a`` and ``b``."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    return (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) + 1e-12)


def _integrate(deltas: np.ndarray) -> np.ndarray:
    """Compose robot-frame pose deltas [N, 3] into map-frame positions [N + 1, 2] from the origin."""
    pose, out = np.zeros(3), [np.zeros(2)]
    for dx, dy, dtheta in deltas.astype(np.float64):
        c, s = np.cos(pose[2]), np.sin(pose[2])
        pose = pose + np.array([c * dx - s * dy, s * dx + c * dy, dtheta])
        out.append(pose[:2].copy())
    return np.array(out)


def _in_frame_of_first(poses: np.ndarray) -> np.ndarray:
    """Positions [N, 2] of map-frame ``poses`` [N, 3] in the robot frame of ``poses[0]``."""
    c, s = np.cos(poses[0, 2]), np.sin(poses[0, 2])
    d = poses[:, :2].astype(np.float64) - poses[0, :2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((a - b) ** 2).sum(-1).mean()))


def accuracy(
    model, bundle: Bundle, variants: list[str], *, steps: int = 64, threads: int = 1, recording=None
) -> list[dict]:
    """Each variant of tokenizer + trunk against fp32 ORT on one trajectory: a realistic drive
    (``export.verify``), or the first ``steps`` windows of ``recording`` (an
    ``export.verify.Recording`` of a recorded episode).

    Reports token and embedding cosine (mean, min), the policy's action MAE when it reads the
    variant's embeddings instead of fp32's, and the ATE (RMS position error) between the paths
    obtained by integrating the odometry head with each. With a recording, also each one's
    action MAE against the expert and ATE against the recorded poses.
    """
    from export.verify import chained_inputs, realistic_inputs

    k = bundle.config.context_steps
    if recording is not None:
        n = min(steps + k - 1, len(recording.ranges))
        inputs = chained_inputs(model, recording.ranges[:n], recording.actions[:n])
        steps = n - k + 1
        expert = recording.actions[k - 1 : n]
        truth = _in_frame_of_first(recording.poses[k - 2 : n])  # path from s_{t-1} of the first window
    else:
        inputs = realistic_inputs(model, steps, np.random.default_rng(0))
    observations = inputs["tokenizer"][0]  # the newest observation of each sliding window
    full = np.concatenate([inputs["trunk"][0][0, : k - 1], np.zeros((steps, bundle.config.n_embd), np.float32)])
    actions = inputs["trunk"][1]

    def run(tokenizer: Graph, trunk: Graph) -> dict[str, np.ndarray]:
        tokens = tokenizer(observations)
        # Rebuild the sliding windows from this runtime's own tokens (the first K-1 are shared).
        history = full.copy()
        history[k - 1 :] = tokens
        windows = np.stack([history[i : i + k] for i in range(steps)])
        embeddings = trunk(windows, actions)
        s_t, s_prev, a_prev = embeddings[:, 2 * (k - 1)], embeddings[:, 2 * (k - 2)], embeddings[:, 2 * (k - 2) + 1]
        out = {"tokens": tokens, "embeddings": embeddings}
        if "policy" in bundle.graphs:
            out["action"] = bundle.heads["policy"](s_t)
        if "odometry" in bundle.graphs:
            out["path"] = _integrate(bundle.heads["odometry"](s_prev, a_prev, s_t))
        return out

    reference = run(bundle.tokenizer, bundle.trunk)
    rows = []
    for variant in variants:
        tokenizer, trunk = (variant_graph(bundle, name, variant, threads) for name in ("tokenizer", "trunk"))
        got = run(tokenizer, trunk)
        token_cos = cosine_rows(got["tokens"], reference["tokens"])
        emb_cos = cosine_rows(got["embeddings"], reference["embeddings"]).ravel()
        row = {
            "variant": variant,
            "steps": steps,
            "inputs": "realistic" if recording is None else f"recorded {recording.name}",
            "token_cos_mean": float(token_cos.mean()),
            "token_cos_min": float(token_cos.min()),
            "embedding_cos_mean": float(emb_cos.mean()),
            "embedding_cos_min": float(emb_cos.min()),
            "embedding_max_abs_diff": float(np.abs(got["embeddings"] - reference["embeddings"]).max()),
        }
        if "action" in got:
            row["action_mae"] = float(np.abs(got["action"] - reference["action"]).mean())
            row["action_mean_abs"] = float(np.abs(reference["action"]).mean())
            if recording is not None:
                row["action_mae_vs_expert_fp32"] = float(np.abs(reference["action"] - expert).mean())
                row["action_mae_vs_expert"] = float(np.abs(got["action"] - expert).mean())
        if "path" in got:
            row["ate_vs_fp32_m"] = _rms(got["path"], reference["path"])
            row["path_length_m"] = float(np.linalg.norm(np.diff(reference["path"], axis=0), axis=-1).sum())
            if recording is not None:
                row["ate_fp32_m"] = _rms(reference["path"], truth)
                row["ate_m"] = _rms(got["path"], truth)
        rows.append(row)
    return rows
