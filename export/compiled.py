"""The ``bf16`` bundle variant: tokenizer and trunk compiled by PyTorch AOTInductor in bfloat16.

Why it exists: this CPU has AMX tiles, which run bfloat16 matrix products several times faster
than fp32, and ONNX Runtime's CPU provider has no bf16 MatMul (docs/export.md). AOTInductor
(``torch.export`` then ``aoti_compile_and_package``, with weight freezing) writes each graph as
a ``.pt2`` package of generated C++ around oneDNN's AMX kernels, with no per-op Python overhead:
measured on the paper preset, the 24-layer trunk takes 0.4-0.5x and the tokenizer 0.2x the
time of the fp32 ONNX graphs, at every batch size.

Why it is opt-in and tied to one machine: the generated code is compiled for this CPU's vector
ISA and runs only under the torch version that wrote it (like a TensorRT engine, it belongs to
the machine it was built on). The manifest records both (``compiled_for``) and the loader
refuses a package whose record does not match the machine, before loading it: code built for
AMX would die with an illegal instruction on a CPU without it. Export on the serving machine.

The graphs take and return float32 arrays with the spec's names and shapes; inputs are cast to
bf16 inside ``CompiledGraph``. What that costs in accuracy is measured at export
(``export.optimize.accuracy``) and recorded in the manifest beside the int8 variant's.

Imported only when a bf16 variant is asked for, so the default serving path stays torch-free.
"""

from __future__ import annotations

import contextlib
import copy
import io
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from export.spec import BATCH, GraphSpec

METHOD = "torch.export + AOTInductor (weight freezing), bfloat16 weights and activations"
MAX_BATCH = 1024  # upper bound of the compiled dynamic batch dimension


def compiled_for() -> dict[str, str]:
    """What a package built here needs from the machine that loads it: the torch version and the
    vector ISA Inductor generates code for (e.g. ``avx512 avx512_vnni amx_tile``)."""
    from torch._inductor.cpu_vec_isa import pick_vec_isa

    return {"torch": torch.__version__, "cpu_isa": str(pick_vec_isa())}


def incompatibility(recorded: dict) -> str | None:
    """Why a package compiled for ``recorded`` cannot run here, or None when it can."""
    here = compiled_for()
    differences = [f"{k} {recorded.get(k)!r} (here {v!r})" for k, v in here.items() if recorded.get(k) != v]
    return "; ".join(differences) or None


def compile_graph(module: nn.Module, spec: GraphSpec, example: tuple[np.ndarray, ...], path: Path) -> None:
    """Compile a bf16 copy of ``module`` (called with ``example``, the spec's inputs) into the
    package ``path``, with the batch dimension dynamic. Needs a C++ compiler."""
    import torch._inductor.config as inductor_config

    module = copy.deepcopy(module).to(torch.bfloat16).eval()
    args = tuple(torch.from_numpy(np.ascontiguousarray(a, np.float32)).to(torch.bfloat16) for a in example)
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    dynamic = tuple({i: batch for i, dim in enumerate(t.shape) if dim == BATCH} for t in spec.inputs)
    with (
        torch.no_grad(),
        warnings.catch_warnings(),
        inductor_config.patch(freezing=True),
        contextlib.redirect_stderr(io.StringIO()),
    ):
        warnings.simplefilter("ignore")  # Inductor's notes on its own heuristics; failures still raise
        program = torch.export.export(module, args, dynamic_shapes=dynamic)
        torch._inductor.aoti_compile_and_package(program, package_path=str(path))


class CompiledGraph:
    """A loaded bf16 package, called like ``export.bundle.Graph``: float32 arrays in spec order
    in, the single output as float32 out."""

    def __init__(self, spec: GraphSpec, path: Path, threads: int = 1):
        self.threads = threads
        self.spec = spec
        self.path = path
        self._runner = torch._inductor.aoti_load_package(str(path))
        example = [np.zeros(t.concrete_shape(1), np.float32) for t in spec.inputs]
        got = self(*example).shape
        want = spec.outputs[0].concrete_shape(1)
        if got != want:
            raise ValueError(f"{path}: output shape at batch 1 is {list(got)}, the spec says {list(want)}")

    @property
    def name(self) -> str:
        return self.spec.name

    def __call__(self, *arrays: np.ndarray) -> np.ndarray:
        if torch.get_num_threads() != self.threads:  # OpenMP's count is per calling thread
            torch.set_num_threads(self.threads)
        tensors = [torch.from_numpy(a).to(torch.bfloat16) for a in self.spec.checked_inputs(arrays)]
        with torch.inference_mode():
            return self._runner(*tensors).float().numpy()
