"""The bundle's contract: which graphs it holds, their file names, tensor names, shapes and dtypes.

The exporter writes graphs to this spec and the loader checks them against it, so the server,
the exporter and the tests all read the names from here. Torch-free on purpose (the loader and
the server import it).

Shapes use the string ``"B"`` for the dynamic batch dimension; every other dimension is fixed
by the model config (the window trunk's length K included: positions are absolute within a
window, so a shorter window is padded to K rather than exported with a dynamic length), except
``"T"``, the number of new steps a streaming trunk's call takes (one per robot normally, more
for a robot that fell behind, K for a /predict window run from an empty cache).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.configuration_pact import PactConfig

BATCH = "B"
STEPS = "T"
SYMBOLIC = (BATCH, STEPS)
DTYPE = "float32"
MANIFEST_FILE = "manifest.json"
FORMAT = "pact-bundle"
FORMAT_VERSION = 1

# The opset every graph is exported at (see docs/export.md for why 17) and the range the
# loader accepts: 17 is the first with a native LayerNormalization op, and ONNX Runtime 1.18+
# runs everything up to 21 on CPU.
OPSET = 17
SUPPORTED_OPSETS = range(17, 22)

TRUNK_GRAPHS = ("tokenizer", "trunk")
HEAD_GRAPHS = ("policy", "odometry", "mapping")
ALL_GRAPHS = TRUNK_GRAPHS + HEAD_GRAPHS

# Optional variants of the backbone's per-scan graphs a bundle may also hold, with the same
# tensor names and shapes as the fp32 graph: int8 is ONNX (`<graph>.int8.onnx`, export/optimize.py),
# bf16 an AOTInductor package compiled for the exporting machine (`<graph>.bf16.pt2`, export/compiled.py).
BUNDLE_VARIANTS = ("fp32", "int8", "bf16")
VARIANT_GRAPHS = TRUNK_GRAPHS
_VARIANT_SUFFIX = {"fp32": ".onnx", "int8": ".int8.onnx", "bf16": ".bf16.pt2"}


def variant_file(graph: str, variant: str) -> str:
    return graph + _VARIANT_SUFFIX[variant]


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[int | str, ...]
    dtype: str = DTYPE

    def to_dict(self) -> dict:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}

    @classmethod
    def from_dict(cls, data: dict) -> TensorSpec:
        return cls(name=data["name"], shape=tuple(data["shape"]), dtype=data["dtype"])

    def concrete_shape(self, batch: int, steps: int = 1) -> tuple[int, ...]:
        return tuple(batch if dim == BATCH else steps if dim == STEPS else int(dim) for dim in self.shape)


@dataclass(frozen=True)
class GraphSpec:
    name: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    @property
    def file(self) -> str:
        return f"{self.name}.onnx"

    def checked_inputs(self, arrays: tuple[np.ndarray, ...]) -> list[np.ndarray]:
        """``arrays`` as contiguous float32, or ValueError naming the input whose count or shape
        is not this graph's (the batch dimension is taken from the first input)."""
        if len(arrays) != len(self.inputs):
            names = ", ".join(t.name for t in self.inputs)
            raise ValueError(f"{self.name} takes {len(self.inputs)} inputs ({names}), got {len(arrays)}")
        arrays = [np.ascontiguousarray(a, dtype=np.float32) for a in arrays]
        batch = arrays[0].shape[0] if arrays[0].ndim else 0
        steps = arrays[0].shape[1] if STEPS in self.inputs[0].shape and arrays[0].ndim > 1 else 1
        for tensor, array in zip(self.inputs, arrays, strict=True):
            if array.shape != tensor.concrete_shape(batch, steps):
                want = "[" + ", ".join(str(d) for d in tensor.shape) + "]"
                raise ValueError(f"{self.name} input {tensor.name!r} must have shape {want}, got {list(array.shape)}")
        return arrays


def observation_shape(cfg: PactConfig) -> tuple[int, ...]:
    """Shape of one raw observation as the tokenizer takes it (without the batch dimension)."""
    if cfg.observation == "lidar":
        return (cfg.scan.num_beams,)
    return (cfg.image_size, cfg.image_size, 3)  # rgb: a decoded frame, HWC, float32 0..255 (RgbTokenizer)


def tokenizer_input_shape(cfg: PactConfig) -> tuple[int, ...]:
    """What the tokenizer graph takes per row: one observation, or a scan-pair tokenizer's
    (s_{t-1}, s_t) [2, num_beams] (model/observations.py builds them)."""
    if cfg.pairs_scans:
        return (2, cfg.scan.num_beams)
    return observation_shape(cfg)


def graph_specs(cfg: PactConfig) -> dict[str, GraphSpec]:
    """Every graph a bundle of ``cfg`` can hold, keyed by graph name."""
    b, d, a = BATCH, cfg.n_embd, cfg.action_input_dim
    specs = [
        GraphSpec(
            "tokenizer", (TensorSpec("observation", (b, *tokenizer_input_shape(cfg))),), (TensorSpec("token", (b, d)),)
        ),
        trunk_spec(cfg),
        GraphSpec("policy", (TensorSpec("state", (b, d)),), (TensorSpec("action", (b, a)),)),
        GraphSpec(
            "odometry",
            (
                TensorSpec("prev_state", (b, d)),
                TensorSpec("prev_action", (b, d)),
                TensorSpec("state", (b, d)),
                *odometry_scan_inputs(cfg),
            ),
            (TensorSpec("pose_delta", (b, 3)),),
        ),
        GraphSpec(
            "mapping",
            (TensorSpec("state", (b, d)), *mapping_scan_input(cfg)),
            (TensorSpec("occupancy_logits", (b, cfg.map_size, cfg.map_size)),),
        ),
    ]
    return {spec.name: spec for spec in specs}


def mapping_scan_input(cfg: PactConfig) -> tuple[TensorSpec, ...]:
    """A mapping head that reads the newest scan takes it, raw in the model's beam layout (REP 117
    inf and NaN kept), as its second input."""
    return (TensorSpec("scan", (BATCH, cfg.scan.num_beams)),) if cfg.mapping_reads_scan else ()


def odometry_scan_inputs(cfg: PactConfig) -> tuple[TensorSpec, ...]:
    """An odometry head that registers the scans takes scans t-1 and t, raw in the model's beam
    layout, after its three embeddings."""
    if not cfg.odometry_registers_scans:
        return ()
    return TensorSpec("prev_scan", (BATCH, cfg.scan.num_beams)), TensorSpec("scan", (BATCH, cfg.scan.num_beams))


def trunk_spec(cfg: PactConfig) -> GraphSpec:
    """The window trunk: a padded K-step window -> its 2K embeddings. The streaming trunk: T new
    steps per robot (each a_{t-1}, then s_t's token) after that robot's cache (keys and values,
    which slots hold a token, the next token's position) -> X(s_t), X(a_{t-1}) and the cache
    after them (model/modeling_pact.py, StreamingTrunk). All-zero cache tensors are empty."""
    b, k, d, a = BATCH, cfg.context_steps, cfg.n_embd, cfg.action_input_dim
    if cfg.trunk == "window":
        return GraphSpec(
            "trunk",
            (TensorSpec("state_tokens", (b, k, d)), TensorSpec("actions", (b, k, a))),
            (TensorSpec("embeddings", (b, 2 * k, d)),),
        )
    t, m = STEPS, cfg.cache_tokens
    cache = (b, cfg.n_layer, 2, cfg.n_head, m, d // cfg.n_head)
    return GraphSpec(
        "trunk",
        (
            TensorSpec("state_tokens", (b, t, d)),
            TensorSpec("prev_actions", (b, t, a)),
            TensorSpec("past_kv", cache),
            TensorSpec("past_mask", (b, m)),
            TensorSpec("past_position", (b,)),
        ),
        (
            TensorSpec("states", (b, t, d)),
            TensorSpec("actions", (b, t, d)),
            TensorSpec("kv", cache),
            TensorSpec("mask", (b, m)),
            TensorSpec("position", (b,)),
        ),
    )


def empty_cache(spec: GraphSpec, batch: int) -> list[np.ndarray]:
    """All-zero cache inputs (kv, mask, position) of a streaming trunk's step graph ``spec`` for
    ``batch`` robots: an episode's start."""
    return [np.zeros(t.concrete_shape(batch), np.float32) for t in spec.inputs[2:]]


def cache_floats(cfg: PactConfig) -> int:
    """Floats a streaming trunk keeps per robot: layers x 2 (keys, values) x (W - 1) x width."""
    return cfg.n_layer * 2 * cfg.cache_tokens * cfg.n_embd
