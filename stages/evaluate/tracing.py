"""A policy's hot modules traced with TorchScript for closed-loop inference: the same kernels
in the same order, without the Python between them.

At batch 1 a prediction is mostly interpreter time: a flow policy's ten Euler steps each run
the action expert's transformer, whose modules check their fast-path conditions and dispatch
op by op in Python. :func:`traced_call` runs one real prediction with forward hooks on the
candidates (every camera's image encoder, the action expert, and the expert's children, e.g.
a diffusion head's denoiser), traces each one that was called with tensors only
(``torch.jit.trace``, under ``no_grad``), and keeps a trace only if it reproduces that call's
output bit for bit; the module's ``forward`` then runs the trace for inputs of the traced
shapes and dtypes, and the eager code for any other. The trace runs without TorchScript's
optimizing executor (``torch.jit.optimized_execution(False)``): no fusion and no profiling
runs, the recorded aten ops one after another. A trial's outcome is the same with or
without it (the trace is checked equal, and it is the same aten kernels), only cheaper.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, TypeVar

import torch
from torch import nn

T = TypeVar("T")


class _Guarded:
    """A module's ``forward``: its trace for inputs shaped like the traced example, else the
    eager ``forward``."""

    def __init__(self, eager: Callable[..., Any], traced: Callable[..., Any],
                 example: tuple[torch.Tensor, ...]) -> None:
        self.eager, self.traced = eager, traced
        self.signature = [(a.shape, a.dtype, a.device) for a in example]

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if (not kwargs and len(args) == len(self.signature)
                and all(isinstance(a, torch.Tensor) and (a.shape, a.dtype, a.device) == s
                        for a, s in zip(args, self.signature))):
            with torch.jit.optimized_execution(False):  # the graph's ops as traced: no fusion
                return self.traced(*args)
        return self.eager(*args, **kwargs)


def candidates(net: nn.Module) -> list[nn.Module]:
    """The modules worth tracing, outermost first: the camera encoders, the action expert,
    its children (a trace of the expert makes those of its children moot)."""
    out: list[nn.Module] = list(getattr(net, "image_encoders", {}).values())
    expert = getattr(net, "expert", None)
    if isinstance(expert, nn.Module):
        out += [expert, *expert.children()]
    return out


def is_traced(module: nn.Module) -> bool:
    return isinstance(module.__dict__.get("forward"), _Guarded)


def traced_call(net: nn.Module, call: Callable[[], T]) -> tuple[T, list[str]]:
    """Run ``call`` (one prediction) once eagerly while recording the candidates' first
    calls, then trace those that took tensors only; -> (call's result, the traced modules'
    class names). A module whose trace does not reproduce its recorded output is left eager."""
    modules = candidates(net)
    seen: dict[int, tuple[tuple, dict, Any]] = {}

    def hook(module: nn.Module, args: tuple, kwargs: dict, output: Any) -> None:
        if id(module) not in seen:  # copies: the caller may reuse its tensors
            seen[id(module)] = (tuple(a.clone() if isinstance(a, torch.Tensor) else a
                                      for a in args), kwargs,
                                output.clone() if isinstance(output, torch.Tensor) else output)

    handles = [m.register_forward_hook(hook, with_kwargs=True) for m in modules]
    try:
        result = call()
    finally:
        for h in handles:
            h.remove()
    done: list[nn.Module] = []
    for m in modules:
        if id(m) not in seen or is_traced(m) or any(_inside(m, d) for d in done):
            continue
        args, kwargs, output = seen[id(m)]
        if kwargs or not args or not all(isinstance(a, torch.Tensor) for a in args):
            continue
        if not isinstance(output, torch.Tensor):
            continue
        traced = _trace(m, args, output)
        if traced is not None:
            m.forward = _Guarded(m.forward, traced, args)  # type: ignore[method-assign]
            done.append(m)
    return result, [type(m).__name__ for m in done]


def _trace(module: nn.Module, args: tuple, output: torch.Tensor) -> Callable[..., Any] | None:
    """``module``'s trace at ``args`` if it reproduces ``output`` bit for bit, else None (a
    module the tracer cannot follow stays eager too)."""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tracer's notes on the shapes it fixes: guarded
        try:
            traced = torch.jit.trace(module, args, check_trace=False)
            with torch.jit.optimized_execution(False):
                same = torch.equal(traced(*args), output)
        except (RuntimeError, TypeError, ValueError):
            return None
    return traced if same else None


def _inside(module: nn.Module, outer: nn.Module) -> bool:
    return any(module is m for m in outer.modules())
