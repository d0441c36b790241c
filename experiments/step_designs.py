"""What other step-graph designs of the streaming trunk would cost on this CPU, beside the export's.

The exported step graph (``trunk.onnx`` of a streaming bundle) is about 1,400 ONNX Runtime
nodes at 24 layers after ORT's own fusions, and its time is not its FLOPs (docs/journal/serving.md).
This benchmark builds, for the same model shape, step graphs from ONNX Runtime's fused
contrib ops (``RotaryEmbedding``, ``MultiHeadAttention`` with a past, ``SkipLayerNormalization``,
``BiasGelu``) and times them beside the exported one, so a redesign is judged before it is built:

- ``contrib``: the export's inputs and outputs (one cache tensor in, the new cache out);
- ``contrib+ring``: one read-only cache per layer and k/v, and only the new tokens' keys and
  values out, written into the robot's ring slots by the caller (attention does not care about
  the order of its keys, so a ring needs no shifting); the ring write is timed with the call;
- ``contrib+ring int8``: the same with ONNX Runtime's dynamic int8 quantization of the MatMuls.

The contrib graphs carry random weights: they are cost models of a design, not a second trunk,
and their outputs are not compared with PyTorch. Times are thread CPU ms per call, medians,
one intra-op thread, back to back and after a 10 ms sleep (the served case; experiments/cold_call.py).

    python experiments/step_designs.py --layers 24 --robots 12
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from loadtests.floor import cpu_ms_after

CONTRIB = "com.microsoft"
CONTRIB_OPS = ("RotaryEmbedding", "MultiHeadAttention", "SkipLayerNormalization", "BiasGelu")


class _GraphBuilder:
    """Nodes and random-weight initializers of one hand-built step graph."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []

    def weight(self, name: str, *shape: int) -> str:
        values = (self.rng.standard_normal(shape) * 0.02).astype(np.float32)
        self.initializers.append(numpy_helper.from_array(values, name))
        return name

    def constant(self, name: str, values: np.ndarray) -> str:
        self.initializers.append(numpy_helper.from_array(np.asarray(values), name))
        return name

    def node(self, op: str, inputs: list[str], outputs: list[str], **attrs) -> None:
        domain = CONTRIB if op in CONTRIB_OPS else ""
        self.nodes.append(helper.make_node(op, inputs, outputs, domain=domain, **attrs))


def contrib_step(layers: int, width: int, heads: int, cache: int, ring: bool) -> onnx.ModelProto:
    """A streaming step of ``layers`` pre-LN blocks from contrib ops (module docstring).
    Inputs: the new tokens ``x`` [B, N, D] (action and state tokens, typed), the additive mask
    ``bias`` [B, 1, N, cache + N], rotary ``positions`` [B, N] into ``cos``/``sin`` [P, hd / 2],
    then the cache (``ring``: ``k{i}``, ``v{i}`` [B, H, cache, hd] per layer; else ``past_kv``
    [B, L, 2, H, cache, hd]). Outputs: ``out`` [B, N, D], then the new keys and values per layer
    (``ring``) or the whole new cache ``new_kv``."""
    g, d, hd = _GraphBuilder(), width, width // heads
    floats = partial(helper.make_tensor_value_info, elem_type=TensorProto.FLOAT)
    inputs = [
        floats("x", shape=["B", "N", d]),
        floats("bias", shape=["B", 1, "N", "S"]),
        helper.make_tensor_value_info("positions", TensorProto.INT64, ["B", "N"]),
        floats("cos", shape=["P", hd // 2]),
        floats("sin", shape=["P", hd // 2]),
    ]
    if not ring:
        inputs.append(floats("past_kv", shape=["B", layers, 2, heads, cache, hd]))
    outputs, presents = ["out"], []
    x, residual, pending_bias = "x", "", ""
    for i in range(layers):
        p = f"l{i}/"
        if ring:
            inputs += [floats(f"k{i}", shape=["B", heads, cache, hd]), floats(f"v{i}", shape=["B", heads, cache, hd])]
            past_k, past_v = f"k{i}", f"v{i}"
        else:
            g.node("Gather", ["past_kv", g.constant(p + "i", np.array(i))], [p + "kv"], axis=1)
            g.node("Gather", [p + "kv", g.constant(p + "zero", np.array(0))], [p + "pk"], axis=1)
            g.node("Gather", [p + "kv", g.constant(p + "one", np.array(1))], [p + "pv"], axis=1)
            past_k, past_v = p + "pk", p + "pv"
        norm = [g.weight(p + "ln1_g", d), g.weight(p + "ln1_b", d)]
        if residual:  # the previous block's MLP output + its bias + the residual, then LN 1: one node
            g.node("SkipLayerNormalization", [x, residual, *norm, pending_bias], [p + "ln1", "", "", p + "res"])
            residual = p + "res"
        else:
            g.node("LayerNormalization", [x, *norm], [p + "ln1"], axis=-1)
            residual = x
        g.node("MatMul", [p + "ln1", g.weight(p + "w_qkv", d, 3 * d)], [p + "qkv0"])
        g.node("Add", [p + "qkv0", g.weight(p + "b_qkv", 3 * d)], [p + "qkv"])
        g.node("Split", [p + "qkv", g.constant(p + "split", np.array([2 * d, d]))], [p + "qk", p + "v"], axis=-1)
        # q and k rotated in one node: 2H heads of hd channels, each turned by its token's position.
        g.node("RotaryEmbedding", [p + "qk", "positions", "cos", "sin"], [p + "qk_rot"], num_heads=2 * heads)
        g.node("Split", [p + "qk_rot", g.constant(p + "split_qk", np.array([d, d]))], [p + "q", p + "k"], axis=-1)
        # The presents (past + new) are asked for even where nothing reads them: without them
        # ONNX Runtime 1.32's CPU kernel does not attend over the past (measured: wrong outputs).
        attention_in = [p + "q", p + "k", p + "v", "", "", "bias", past_k, past_v]
        g.node("MultiHeadAttention", attention_in, [p + "att", p + "present_k", p + "present_v"], num_heads=heads)
        if ring:
            outputs += [p + "k", p + "v"]
        else:
            axis = g.constant(p + "axis", np.array([1]))
            g.node("Unsqueeze", [p + "present_k", axis], [p + "uk"])
            g.node("Unsqueeze", [p + "present_v", axis], [p + "uv"])
            g.node("Concat", [p + "uk", p + "uv"], [p + "present"], axis=1)
            g.node("Unsqueeze", [p + "present", axis], [p + "layer_present"])
            presents.append(p + "layer_present")
        g.node("MatMul", [p + "att", g.weight(p + "w_proj", d, d)], [p + "proj"])
        norm2 = [g.weight(p + "ln2_g", d), g.weight(p + "ln2_b", d), g.weight(p + "b_proj", d)]
        g.node("SkipLayerNormalization", [p + "proj", residual, *norm2], [p + "ln2", "", "", p + "mid"])
        residual = p + "mid"
        g.node("MatMul", [p + "ln2", g.weight(p + "w_fc", d, 4 * d)], [p + "fc"])
        g.node("BiasGelu", [p + "fc", g.weight(p + "b_fc", 4 * d)], [p + "gelu"])
        g.node("MatMul", [p + "gelu", g.weight(p + "w_out", 4 * d, d)], [p + "mlp"])
        x, pending_bias = p + "mlp", g.weight(p + "b_out", d)
    g.node("SkipLayerNormalization", [x, residual, g.weight("lnf_g", d), g.weight("lnf_b", d), pending_bias], ["out"])
    if not ring:
        g.node("Concat", presents, ["all_kv"], axis=1)
        last = [g.constant(name, np.array([v])) for name, v in (("start", -cache), ("end", 2**62), ("axis", 4))]
        g.node("Slice", ["all_kv", *last], ["new_kv"])
        outputs.append("new_kv")
    graph = helper.make_graph(g.nodes, "step", inputs, [floats(o, shape=None) for o in outputs], g.initializers)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid(CONTRIB, 1)])


def _session(path: Path):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def contrib_call(path: Path, cfg, robots: int, ring: bool, rng: np.random.Generator) -> Callable[[], object]:
    """One served step of ``robots`` robots through the contrib graph at ``path`` (with the ring
    write for ``ring``)."""
    session = _session(path)
    layers, d, heads, cache, n = cfg.n_layer, cfg.n_embd, cfg.n_head, cfg.cache_tokens, 2
    hd = d // heads
    angles = rng.uniform(0, 2 * np.pi, (robots * n, hd // 2)).astype(np.float32)
    feeds = {
        "x": rng.standard_normal((robots, n, d)).astype(np.float32),
        "bias": np.zeros((robots, 1, n, cache + n), np.float32),
        "positions": np.arange(robots * n).reshape(robots, n),
        "cos": np.cos(angles),
        "sin": np.sin(angles),
    }
    if not ring:
        feeds["past_kv"] = rng.standard_normal((robots, layers, 2, heads, cache, hd)).astype(np.float32)
        return partial(session.run, None, feeds)
    rings = rng.standard_normal((layers, 2, robots, heads, cache, hd)).astype(np.float32)
    for i in range(layers):
        feeds[f"k{i}"], feeds[f"v{i}"] = rings[i, 0], rings[i, 1]
    slots = np.arange(n)

    def step() -> None:
        out = session.run(None, feeds)
        new = np.stack(out[1:]).reshape(layers, 2, robots, n, heads, hd)  # [L, k/v, B, N, H, hd]
        rings[:, :, :, :, slots % cache] = new.transpose(0, 1, 2, 4, 3, 5)
        slots[:] += n

    return step


def measure(window_bundle: Path, streaming_bundle: Path, robots: int, repeats: int) -> dict:
    """{batch: {design: {"back to back": ms, "after 10 ms": ms}}} at batch 1 and ``robots``,
    the window trunk's exported graph beside the streaming one's (two bundles of one model shape)."""
    from export.bundle import load_bundle
    from export.verify import random_inputs
    from loadtests.floor import served_trunk_inputs

    rng = np.random.default_rng(0)
    bundles = {"window": window_bundle, "streaming": streaming_bundle}
    loaded = {k: load_bundle(p, graphs=["trunk"], intra_op_threads=1, cache=False) for k, p in bundles.items()}
    cfg, layers = loaded["streaming"].config, loaded["streaming"].config.n_layer
    waits = {"back to back": lambda: None, "after 10 ms": partial(time.sleep, 0.010)}
    out: dict = {"layers": layers, "nodes": {}}
    with tempfile.TemporaryDirectory(prefix="pact-step-designs-") as tmp:
        paths = {}
        for name, ring in (("contrib", False), ("contrib+ring", True)):
            paths[name] = Path(tmp) / f"{name}.onnx"
            model = contrib_step(layers, cfg.n_embd, cfg.n_head, cfg.cache_tokens, ring)
            out["nodes"][name] = len(model.graph.node)
            onnx.save(model, paths[name])
        from onnxruntime.quantization import QuantType, quantize_dynamic

        paths["contrib+ring int8"] = Path(tmp) / "ring-int8.onnx"
        quantize_dynamic(
            paths["contrib+ring"],
            paths["contrib+ring int8"],
            weight_type=QuantType.QInt8,
            op_types_to_quantize=["MatMul"],
            extra_options={"DefaultTensorType": TensorProto.FLOAT},  # the contrib ops defeat shape inference
        )
        for batch in sorted({1, robots}):
            calls = {
                kind: partial(g.trunk, *served_trunk_inputs(random_inputs(g.config, batch, rng)["trunk"]))
                for kind, g in (("window (exported)", loaded["window"]), ("streaming (exported)", loaded["streaming"]))
            }
            for name, path in paths.items():
                calls[name] = contrib_call(path, cfg, batch, name != "contrib", rng)
            for call in calls.values():
                for _ in range(10):
                    call()
            rows: dict[str, dict[str, float]] = {name: {} for name in calls}
            for wait_name, wait in waits.items():  # alternating designs within each gap: a noisy machine hits all
                samples: dict[str, list[float]] = {name: [] for name in calls}
                for _ in range(repeats):
                    for name, call in calls.items():
                        samples[name].append(cpu_ms_after(call, wait, 1))
                for name, values in samples.items():
                    rows[name][wait_name] = round(float(np.median(values)), 3)
            out[str(batch)] = rows
    return out


def describe(result: dict) -> str:
    lines = [f"streaming step designs at {result['layers']} layers (thread CPU ms per call, one intra-op thread)"]
    for batch, rows in result.items():
        if batch in ("layers", "nodes"):
            continue
        window = rows["window (exported)"]
        lines.append(f"  batch {batch}:")
        for name, row in rows.items():
            cells = "  ".join(f"{gap} {ms:7.3f} ({window[gap] / ms:5.2f}x)" for gap, ms in row.items())
            nodes = f"  [{result['nodes'][name]} nodes]" if name in result["nodes"] else ""
            lines.append(f"    {name:22s} {cells}{nodes}")
    lines.append("  (x: the window trunk's time over the design's, per call of the same robots: #25's target is 10x)")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--layers", type=int, default=24, help="paper-preset layers (a random model, exported once)")
    parser.add_argument("--robots", type=int, default=12, help="the batched case beside batch 1")
    parser.add_argument("--repeats", type=int, default=100, help="calls per design and gap")
    parser.add_argument("--json", type=Path, help="also write the result here")
    args = parser.parse_args()
    from loadtests.bundles import prepare_model

    window, streaming = (prepare_model(args.layers, 0, None, None, trunk=t)[0] for t in ("window", "streaming"))
    result = measure(window, streaming, args.robots, args.repeats)
    print(describe(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
