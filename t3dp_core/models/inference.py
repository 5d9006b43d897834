"""Fast CPU inference of the DP3 denoiser, and the plain path it is measured against.

One chunk is ``num_inference_steps`` (10) sequential calls of the U-Net on batch 1. What costs time there
depends on the width (measured with ``t3dp bench policy``, one thread):

* narrow U-Nets (the ``cpu`` preset, 32-64-128): per-operator overhead. A U-Net step is ~120 small
  operators (convolutions on 4-16 time steps, GroupNorm, Mish, FiLM) of a few microseconds of arithmetic each;
  the Python module calls around them cost as much as the arithmetic. :class:`TracedDenoiser` records the
  step once with :func:`torch.jit.trace` (TorchScript: no compiler needed, ~1 s) and replays the graph, so
  the Python side is paid once per chunk instead of once per operator. The graph is the same aten operators
  in the same order: the output is bit-identical to the eager step.
* wide U-Nets (the ``paper`` preset, 512-1024-2048, 255 M parameters): a step reads ~1 GB of weights, and
  PyTorch's CPU ``conv1d`` on 4-16 time steps takes an im2col path that reads them slowly. Convolutions with
  ``in_channels * kernel_size >= MATMUL_CONV_MIN_INNER`` (the blocks' and the stride-2 downsamples) are traced as one matrix product over the unfolded
  input (:func:`conv1d_as_matmul`; same arithmetic, another summation order: equal within float32 rounding).

TorchScript is in maintenance in torch 2.13 (``torch.jit.trace`` warns that it is deprecated; the warning is
silenced here) and t3dp pins that torch. ``torch.export`` is its successor, but its module runs the graph node
by node in Python: 14 ms per ``cpu`` step against 10 ms eager and 4 ms traced (measured). If a later torch
drops TorchScript, ``inference: eager`` (bundle / policy node) is the exact fallback.

Why not ``torch.compile``: on this 2-core CPU it compiled the ``cpu`` preset's U-Net for 20 s with a warm
cache (170 s cold) and then ran it 1.15x faster than eager, against ~1.9x for the trace, which costs ~1 s and
needs no C++ toolchain on the robot. bf16 autocast needs AMX / AVX512-BF16; without them (AVX2 only, as this
machine) a bf16 convolution was 2-13x *slower* than fp32, so it is not used here.

The reference :func:`sample_reference` is DP3's own sampling loop (the FiLM linears evaluated inside every
step, eager modules): ``t3dp bench policy`` times it beside the optimised :meth:`DP3Policy.sample` and
checks that both give the same actions.
"""

from __future__ import annotations

import contextlib
import threading
import types
from collections.abc import Iterator
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from t3dp_core.models import onnx_cpu
from t3dp_core.models.backend import BACKENDS, DEFAULT_BACKEND, Backend

__all__ = [
    "BACKENDS",
    "Backend",
    "DEFAULT_BACKEND",
    "MATMUL_CONV_MIN_INNER",
    "OnnxDenoiser",
    "TracedDenoiser",
    "conv1d_as_matmul",
    "make_denoiser",
    "sample_reference",
]


#: Convolutions whose ``in_channels * kernel_size`` reaches this run as a matrix product in a traced denoiser.
#: Measured per convolution on 4-16 time steps (one thread): at 512 channels (2560) conv1d and the matrix
#: product take the same time, at 1024 (5120) the product is ~1.8x faster and at 2048 ~1.4x; at 128 channels
#: and below conv1d is faster. The ``cpu`` preset has none (its widest is 256 x 5), so its trace is exact.
MATMUL_CONV_MIN_INNER = 4096


def conv1d_as_matmul(x: Tensor, conv: nn.Conv1d) -> Tensor:
    """``conv(x)`` for an undilated, ungrouped, zero-padded :class:`torch.nn.Conv1d` (any stride) as one matrix
    product: x (B, C_in, T) -> (B, C_out, T_out). Equal to ``conv(x)`` within float32 rounding."""
    k, stride = conv.kernel_size[0], conv.stride[0]
    pad = conv.padding[0]
    assert isinstance(pad, int)
    cols = F.pad(x, (pad, pad)).unfold(2, k, stride)  # (B, C_in, T_out, k)
    cols = cols.permute(0, 1, 3, 2).reshape(x.shape[0], conv.in_channels * k, -1)  # (B, C_in * k, T_out)
    out = torch.matmul(conv.weight.reshape(conv.out_channels, -1), cols)
    if conv.bias is not None:
        out = out + conv.bias[:, None]
    return out


def _matmul_eligible(conv: nn.Module, min_inner: int) -> bool:
    return (type(conv) is nn.Conv1d and conv.dilation == (1,) and conv.groups == 1
            and conv.padding_mode == "zeros" and isinstance(conv.padding, tuple)
            and conv.in_channels * conv.kernel_size[0] >= min_inner)


@contextlib.contextmanager
def _convs_as_matmul(model: nn.Module, min_inner: int) -> Iterator[int]:
    """While active, eligible convolutions of ``model`` run :func:`conv1d_as_matmul` (yields how many); used
    only around tracing, so that the recorded graph holds the matrix product and eager calls never change."""
    patched = [m for m in model.modules() if _matmul_eligible(m, min_inner)]
    for conv in patched:
        conv.forward = types.MethodType(_patched_forward, conv)  # type: ignore[method-assign]
    try:
        yield len(patched)
    finally:
        for conv in patched:
            del conv.forward  # back to the class's forward


def _patched_forward(self: nn.Conv1d, x: Tensor) -> Tensor:
    return conv1d_as_matmul(x, self)


class _Step(nn.Module):
    """``ConditionalUnet1D.forward`` with precomputed FiLM as a traceable (sample, film list) module."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, sample: Tensor, film: list[Tensor]) -> Tensor:
        return self.model(sample, 0, film=film)


class TracedDenoiser:
    """One denoising step of a :class:`~t3dp_core.models.unet1d.ConditionalUnet1D` as a TorchScript trace.

    ``denoiser(sample, film)`` equals ``model(sample, t, film=film)`` (the step is in the FiLM); a trace is
    recorded on the first call of each input shape and reused. The trace shares the model's parameters
    (not frozen), so loading new weights into the model in place is seen by the next call; a change of
    architecture needs a new denoiser. Call it under ``torch.no_grad()`` or ``torch.inference_mode()``. While a
    trace is recorded (first call of a shape) the model's wide convolutions are patched: do not run the model
    eagerly from another thread then (the bundle traces in :meth:`~t3dp_core.bundle.PolicyBundle.warm_up`).
    """

    def __init__(self, model: nn.Module, *, matmul_min_inner: int = MATMUL_CONV_MIN_INNER) -> None:
        if matmul_min_inner < 1:
            raise ValueError(f"TracedDenoiser: matmul_min_inner must be >= 1, got {matmul_min_inner}")
        self.model = model
        self.matmul_min_inner = matmul_min_inner
        self._traces: dict[tuple, torch.jit.ScriptModule] = {}
        self._lock = threading.Lock()  # tracing patches the shared model's convolutions for its duration
        #: How many convolutions the traces run as matrix products (set by the first trace).
        self.matmul_convs = 0

    def __call__(self, sample: Tensor, film: list[Tensor]) -> Tensor:
        key = (tuple(sample.shape), sample.dtype, tuple(tuple(f.shape) for f in film))
        trace = self._traces.get(key)
        if trace is None:
            with self._lock:
                trace = self._traces.get(key)
                if trace is None:
                    trace = self._traces[key] = self._trace(sample, film)
        return trace(sample, film)

    def _trace(self, sample: Tensor, film: list[Tensor]) -> torch.jit.ScriptModule:
        if self.model.training:
            raise RuntimeError("TracedDenoiser: the model is in training mode; call .eval() first")
        with torch.inference_mode(False), torch.no_grad(), _convs_as_matmul(self.model, self.matmul_min_inner) as n:
            self.matmul_convs = n
            example = (sample.clone(), [f.clone() for f in film])  # tensors made outside inference mode
            with _quiet_tracer():
                return torch.jit.trace(_Step(self.model), example, check_trace=False)


@contextlib.contextmanager
def _quiet_tracer() -> Iterator[None]:
    """The U-Net's shape checks become constants of the trace (TracerWarning; the trace is keyed by shape), and
    torch 2.13 marks TorchScript deprecated (DeprecationWarning; still supported, see the module docstring)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message=r".*torch\.jit.*deprecated", category=DeprecationWarning)
        yield


class OnnxDenoiser:
    """One denoising step exported to ONNX (opset 17) and run by ONNX Runtime on the CPU with torch's thread count.

    ``denoiser(sample, film)`` equals ``model(sample, t, film=film)`` within float32 rounding (ONNX Runtime fuses
    and reorders: ~5e-7 per step at the ``cpu`` widths, ~2e-6 at the ``paper`` widths; ``tests/test_inference.py``
    bounds a whole chunk). Why: ONNX Runtime's kernels and its per-operator dispatch beat the TorchScript
    interpreter on both ends, the ``cpu`` preset's ~120 small operators and the ``paper`` preset's wide
    convolutions (measured one step at a time, one AVX2 core, the two alternating: 1.6 against 2.5 ms per step at
    the ``cpu`` widths, 180 against 305 ms at the ``paper`` widths; ``t3dp bench policy`` times whole chunks).
    An export is made on the first call of each input shape (~1 s at the ``cpu`` widths, ~30 s and 1 GB at the
    ``paper`` ones; :meth:`PolicyBundle.warm_up` makes it before the first chunk) and made again when a weight of
    the model was written in place (the graph holds a copy of the weights). A sample on another device (a GPU)
    runs the TorchScript trace instead (CUDA graphs are the lever there, not ONNX Runtime on the CPU).
    """

    #: Exports made in this process (tests read it).
    exports = 0

    def __init__(self, model: nn.Module) -> None:
        self.model = model
        self._params = list(model.parameters())
        self._sessions: dict[tuple, tuple[tuple[int, ...], object, list[str]]] = {}
        self._lock = threading.Lock()
        self._traced: TracedDenoiser | None = None
        #: For ``t3dp bench policy`` (as :class:`TracedDenoiser`): no convolution is rewritten here.
        self.matmul_convs = 0

    def __call__(self, sample: Tensor, film: list[Tensor]) -> Tensor:
        if sample.device.type != "cpu":
            if self._traced is None:
                self._traced = TracedDenoiser(self.model)
            return self._traced(sample, film)
        key = (tuple(sample.shape), sample.dtype, tuple(tuple(f.shape) for f in film))
        version = onnx_cpu.weights_version(self._params)
        entry = self._sessions.get(key)
        if entry is None or entry[0] != version:
            with self._lock:
                entry = self._sessions.get(key)
                if entry is None or entry[0] != version:
                    entry = self._sessions[key] = (version, *self._export(sample, film))
        _, session, names = entry
        arrays = [sample, *film]
        feed = {name: np.ascontiguousarray(arrays[i].numpy()) for i, name in names}
        return torch.from_numpy(session.run(None, feed)[0])

    def _export(self, sample: Tensor, film: list[Tensor]) -> tuple[object, list[tuple[int, str]]]:
        import io
        import warnings

        if self.model.training:
            raise RuntimeError("OnnxDenoiser: the model is in training mode; call .eval() first")
        type(self).exports += 1
        names = ["sample", *(f"film{i}" for i in range(len(film)))]
        buffer = io.BytesIO()
        step = _Step(self.model)
        # the exporter restores the wrapper's mode on every module it holds afterwards: a new module says
        # training, which would leave the policy's dropout and the like on
        step.training = False
        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the tracer's constant shape checks; torch's deprecation of this exporter
            torch.onnx.export(step, (sample.clone(), [f.clone() for f in film]), buffer, dynamo=False,
                              input_names=names, output_names=["out"], opset_version=17)
        session = onnx_cpu.cpu_session(buffer.getvalue())
        wanted = {i.name for i in session.get_inputs()}  # an input the graph does not read is left out
        return session, [(i, n) for i, n in enumerate(names) if n in wanted]


def make_denoiser(model: nn.Module, backend: Backend):
    """The step function :meth:`DP3Policy.sample` calls: ``None`` for eager (the model itself), an
    :class:`OnnxDenoiser` for ``onnx``, a :class:`TracedDenoiser` for ``traced``."""
    if backend == "eager":
        return None
    if backend == "onnx":
        if not onnx_cpu.available():
            raise ValueError("inference 'onnx' needs the onnxruntime and onnx packages (dependencies of t3dp: "
                             "reinstall it), or choose inference 'traced'")
        return OnnxDenoiser(model)
    if backend == "traced":
        return TracedDenoiser(model)
    raise ValueError(f"inference backend must be one of {', '.join(BACKENDS)}, got {backend!r}")


@torch.no_grad()
def sample_reference(policy, point_cloud: Tensor, state: Tensor, cond: Tensor | None = None,
                     generator: torch.Generator | None = None) -> Tensor:
    """DP3's sampling loop as the official code runs it: eager modules, the diffusion-step embedding and
    every block's FiLM linear evaluated inside each of the ``num_inference_steps`` steps. Same noise and
    arithmetic as :meth:`DP3Policy.sample` (batched FiLM: equal within float32 rounding); the baseline of
    ``t3dp bench policy``."""
    cfg = policy.cfg
    global_cond = policy.global_condition(point_cloud, state, cond)
    shape = (global_cond.shape[0], cfg.horizon, cfg.action_dim)
    noise_device = generator.device if generator is not None else global_cond.device
    trajectory = torch.randn(shape, generator=generator, device=noise_device, dtype=global_cond.dtype).to(global_cond.device)
    scheduler = policy.noise_scheduler
    scheduler.set_timesteps(cfg.num_inference_steps, device=global_cond.device)
    for t in scheduler.timesteps:
        model_output = policy.model(trajectory, t, global_cond if cfg.global_cond_dim > 0 else None)
        trajectory = scheduler.step(model_output, t, trajectory).prev_sample
    return trajectory
