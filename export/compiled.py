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
import ctypes
import functools
import io
import logging
import tempfile
import warnings
import zipfile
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


def native_bf16() -> bool | None:
    """Whether this CPU multiplies bf16 matrices in hardware (AMX tiles or AVX512-BF16); None when
    torch cannot tell. Without either, oneDNN emulates bf16 through fp32 and the variant is far
    slower than the fp32 ONNX graphs: 10-14x measured on an AVX2-only AMD EPYC (docs/export.md)."""
    checks = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    if None in checks:
        return None
    return any(check() for check in checks)


@functools.cache  # once per process: a bundle loads two bf16 graphs
def warn_if_emulated() -> None:
    """Say so when bf16 would run emulated here: a user asked for it to be faster, and it is not."""
    if native_bf16() is False:
        logging.getLogger("pact.export").warning(
            "this CPU has neither AMX nor AVX512-BF16: the bf16 variant runs emulated, about 10x slower than "
            "fp32 (measured on AVX2, docs/export.md); serve fp32 (the default) or int8 on this machine"
        )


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


class _Container:
    """The model container of a package's compiled library, run through AOTInductor's C ABI.

    Why not ``torch._inductor.aoti_load_package``: its Python binding holds the GIL for the
    whole run (measured: a Python thread beside a 24-layer trunk call ran at a quarter of its
    speed), which would stall the backbone's intake thread and every Zenoh callback for the
    length of each trunk call. A ``ctypes.CDLL`` call releases the GIL, as ONNX Runtime does.
    The calls follow the ABI's ownership rules: input handles are stolen by the run, output
    handles are stolen back by the caller.
    """

    def __init__(self, package: Path):
        with zipfile.ZipFile(package) as archive:
            libraries = [n for n in archive.namelist() if n.endswith(".so")]
            if len(libraries) != 1:
                raise ValueError(f"{package}: expected one compiled library in the package, found {len(libraries)}")
            with tempfile.TemporaryDirectory(prefix="pact-bf16-") as tmp:  # the mapping outlives the file
                self._lib = ctypes.CDLL(archive.extract(libraries[0], tmp))
        self._handle = ctypes.c_void_p()
        self._check(
            self._lib.AOTInductorModelContainerCreateWithDevice(ctypes.byref(self._handle), 1, b"cpu", None), "create"
        )
        count = ctypes.c_size_t()
        self._check(self._lib.AOTInductorModelContainerGetNumOutputs(self._handle, ctypes.byref(count)), "outputs")
        self._outputs = count.value

    @staticmethod
    def _check(code: int, what: str) -> None:
        if code != 0:
            raise RuntimeError(f"AOTInductor {what} failed (error {code}; details on stderr)")

    def run(self, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
        handles = [_capsule_pointer(c, None) for c in torch._C._aoti.unsafe_alloc_void_ptrs_from_tensors(inputs)]
        input_array = (ctypes.c_void_p * len(handles))(*handles)
        output_array = (ctypes.c_void_p * self._outputs)()
        code = self._lib.AOTInductorModelContainerRun(
            self._handle, input_array, len(handles), output_array, self._outputs, None, None
        )
        self._check(code, "run")
        capsules = [_capsule(pointer) for pointer in output_array]
        return torch._C._aoti.alloc_tensors_by_stealing_from_void_ptrs(capsules)

    def __del__(self) -> None:
        if getattr(self, "_handle", None) and self._handle.value:
            self._lib.AOTInductorModelContainerDelete(self._handle)


_capsule_pointer = ctypes.pythonapi.PyCapsule_GetPointer
_capsule_pointer.restype, _capsule_pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
_new_capsule = ctypes.pythonapi.PyCapsule_New
_new_capsule.restype, _new_capsule.argtypes = ctypes.py_object, [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p]


def _capsule(pointer: int):
    """A tensor handle as the unnamed PyCapsule torch's AOTI helpers take."""
    return _new_capsule(pointer, None, None)


class CompiledGraph:
    """A loaded bf16 package, called like ``export.bundle.Graph``: float32 arrays in spec order
    in, the single output as float32 out."""

    def __init__(self, spec: GraphSpec, path: Path, threads: int = 1):
        self.threads = threads
        self.spec = spec
        self.path = path
        self._container = _Container(path)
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
        (output,) = self._container.run(tensors)
        return output.float().numpy()
