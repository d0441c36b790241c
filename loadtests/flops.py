"""FLOPs per robot-step and the GEMM peak they are compared against, both measured here.

FLOPs are counted on the real model with ``torch.utils.flop_counter`` (one owner of the
architecture: the model itself), plus the attention products, which the counter does not see
when PyTorch runs scaled-dot-product attention on the CPU. Only matrix products and
convolutions count, the work a GEMM peak bounds.

The peak is an ONNX Runtime MatMul of square fp32 matrices, the engine and GEMM kernels the
backbone serves with, timed in the same run as the load test so both see the same machine.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StepFlops:
    """GFLOP of one robot-step, by part (``serving``: one new scan; ``baseline``: all K)."""

    tokenizer_one_scan: float
    trunk_window: float  # the trunk's call per step: a K-step window, or a streaming trunk's one step
    heads: dict[str, float]

    @property
    def serving(self) -> float:
        return self.tokenizer_one_scan + self.trunk_window + sum(self.heads.values())

    def baseline(self, context_steps: int) -> float:
        """The paper's way: tokenize the whole K-window every step, then trunk and policy."""
        return context_steps * self.tokenizer_one_scan + self.trunk_window + self.heads["policy"]

    def to_dict(self, context_steps: int) -> dict[str, float]:
        return {
            "tokenizer_one_scan": round(self.tokenizer_one_scan, 4),
            "trunk_window": round(self.trunk_window, 4),
            **{f"head_{k}": round(v, 4) for k, v in self.heads.items()},
            "serving_step": round(self.serving, 4),
            "baseline_step": round(self.baseline(context_steps), 4),
        }


def step_flops(cfg) -> StepFlops:
    """Count GFLOP of each part for config ``cfg`` (a PactConfig) at batch 1, full window."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from model.modeling_pact import PactModel

    model = PactModel(cfg.replace(dropout=0.0)).eval()
    k, d = cfg.context_steps, cfg.n_embd

    def count(fn) -> tuple[float, dict]:
        counter = FlopCounterMode(display=False)
        with torch.no_grad(), counter:
            fn()
        return counter.get_total_flops() / 1e9, counter.get_flop_counts().get("Global", {})

    tokens = torch.zeros(1, k, d)
    actions = torch.zeros(1, k, cfg.action_input_dim)
    tok, _ = count(lambda: model.tokenize(_one_observation(cfg)))
    if cfg.trunk == "streaming":  # a served step: two new tokens against the cache (its attention is explicit matmuls)
        cache = model.trunk.empty_cache(1)
        trunk, _ = count(lambda: model.trunk.step(tokens[:, :1], actions[:, :1], *cache))
    else:
        trunk, ops = count(lambda: model.trunk(tokens, actions))
        if not any("attention" in str(op) for op in ops):
            t = 2 * k  # QK^T and AV over the 2K-token window, every layer
            trunk += cfg.n_layer * 2 * (2 * t * t * d) / 1e9
    e = torch.zeros(1, d)
    heads = {
        "policy": count(lambda: model.heads["policy"](e))[0],
        "odometry": count(lambda: model.heads["odometry"](e, e, e))[0],
        "mapping": count(lambda: model.heads["mapping"](e))[0],
    }
    return StepFlops(tok, trunk, heads)


def step_numbers(cfg, rate_hz: float, peak: dict, result: dict) -> dict:
    """FLOPs per robot-step of model ``cfg``, achieved GFLOP/s and the FLOP-bound robot limit."""
    flops = step_flops(cfg)
    answered_per_s = result["rate_hz_per_robot"]["mean"] * result["robots"]
    return {
        "gflop_per_step": flops.to_dict(cfg.context_steps),
        "achieved_gflops": round(flops.serving * answered_per_s, 3),
        "fraction_of_peak": round(flops.serving * answered_per_s / peak["gflops"], 4),
        "flop_bound_robots": int(peak["gflops"] / (flops.serving * rate_hz)),
    }


def _one_observation(cfg):
    """[1, 1, *observation] as the tokenizer graph takes it (export.spec owns the shapes)."""
    import torch

    from export.spec import tokenizer_input_shape

    return torch.full((1, 1, *tokenizer_input_shape(cfg)), 5.0)


def gemm_peak_gflops(threads: int, n: int = 1024, seconds: float = 1.0) -> float:
    """Best GFLOP/s of an ONNX Runtime fp32 MatMul [n, n] x [n, n] on ``threads`` threads."""
    import onnxruntime as ort
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["c"])],
        "gemm_peak",
        [helper.make_tensor_value_info(x, TensorProto.FLOAT, [n, n]) for x in ("a", "b")],
        [helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feeds = {x: rng.standard_normal((n, n), dtype=np.float32) for x in ("a", "b")}
    session.run(None, feeds)  # warm-up: thread pool, packing buffers
    best = float("inf")
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline:
        t0 = time.perf_counter()
        session.run(None, feeds)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9
