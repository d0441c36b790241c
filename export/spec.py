"""The bundle's contract: which graphs it holds, their file names, tensor names, shapes and dtypes.

The exporter writes graphs to this spec and the loader checks them against it, so the server,
the exporter and the tests all read the names from here. Torch-free on purpose (the loader and
the server import it).

Shapes use the string ``"B"`` for the dynamic batch dimension; every other dimension is fixed
by the model config (the trunk's window length K included: positions are absolute within a
window, so a shorter window is padded to K rather than exported with a dynamic length).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.configuration_pact import PactConfig

BATCH = "B"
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

    def concrete_shape(self, batch: int) -> tuple[int, ...]:
        return tuple(batch if dim == BATCH else int(dim) for dim in self.shape)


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
        for tensor, array in zip(self.inputs, arrays, strict=True):
            if array.shape != tensor.concrete_shape(batch):
                want = "[" + ", ".join(str(d) for d in tensor.shape) + "]"
                raise ValueError(f"{self.name} input {tensor.name!r} must have shape {want}, got {list(array.shape)}")
        return arrays


def observation_shape(cfg: PactConfig) -> tuple[int, ...]:
    """Shape of one raw observation as the tokenizer takes it (without the batch dimension)."""
    if cfg.observation == "lidar":
        return (cfg.scan.num_beams,)
    if cfg.observation == "bev":
        return (1, cfg.bev_size, cfg.bev_size)
    return (cfg.image_size, cfg.image_size, 3)  # rgb: a decoded frame, HWC, float32 0..255 (RgbTokenizer)


def graph_specs(cfg: PactConfig) -> dict[str, GraphSpec]:
    """Every graph a bundle of ``cfg`` can hold, keyed by graph name."""
    b, k, d, a = BATCH, cfg.context_steps, cfg.n_embd, cfg.action_input_dim
    specs = [
        GraphSpec(
            "tokenizer", (TensorSpec("observation", (b, *observation_shape(cfg))),), (TensorSpec("token", (b, d)),)
        ),
        GraphSpec(
            "trunk",
            (TensorSpec("state_tokens", (b, k, d)), TensorSpec("actions", (b, k, a))),
            (TensorSpec("embeddings", (b, 2 * k, d)),),
        ),
        GraphSpec("policy", (TensorSpec("state", (b, d)),), (TensorSpec("action", (b, a)),)),
        GraphSpec(
            "odometry",
            (TensorSpec("prev_state", (b, d)), TensorSpec("prev_action", (b, d)), TensorSpec("state", (b, d))),
            (TensorSpec("pose_delta", (b, 3)),),
        ),
        GraphSpec(
            "mapping",
            (TensorSpec("state", (b, d)),),
            (TensorSpec("occupancy_logits", (b, cfg.map_size, cfg.map_size)),),
        ),
    ]
    return {spec.name: spec for spec in specs}
