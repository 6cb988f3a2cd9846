"""The serving forward pass as TorchScript traces: the frozen encoder once, the trunk per adapter state.

Why: eager PyTorch gives up and retakes the GIL around each of the forward's few hundred small ops, and
runs Python for every module call. In the inference service the batcher threads share the interpreter
with the event loop, which holds the GIL for milliseconds at a time while it parses requests and writes
responses, so every op could wait for it. A traced graph runs all its ops in C++ after one release of the
GIL, and it skips the per-module Python besides: `expres bench policy` times both in rotation. Outputs are bitwise those of the eager modules
(tests), so embeddings and actions do not move.

The trunk's trace bakes in which PEFT adapter was active (PEFT picks it in Python, which the tracer
freezes), so traces are kept per adapter: one graph per (adapter or base, with or without a state), each
computing its adapter whatever the module's active one is later. That is what lets one batch serve
several adapters at once. Loading or deleting an adapter rebuilds PEFT's layers, so `forget_trunk()`
drops every trace and the next forward of each adapter traces again (a fraction of a second; the
inference engine does it when it loads, between two batches, rather than in a request's forward pass). Traces run with the JIT's optimisations off: the profiling
executor re-specialises on every new batch size, stalling tens to hundreds of milliseconds the first
time each size is seen, while the plain interpreter was as fast here.

`torch.jit.trace` is deprecated in favour of torch.compile and torch.export. Neither fits yet: an
exported program runs as Python, one GIL round trip per op again, and torch.compile generates and
compiles C++ at start-up (and for new shapes), a toolchain every deployment would need. A module that
cannot be traced runs eagerly, with a warning.
"""

from __future__ import annotations

import logging
import threading
import warnings
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

logger = logging.getLogger("expres.policy")

TensorFn = Callable[..., Any]


class TracedForward:
    def __init__(self, encoder: nn.Module, trunk: nn.Module, enabled: bool = True) -> None:
        self._encoder_module = encoder
        self._trunk_module = trunk
        self.enabled = enabled
        self._encoder: TensorFn | None = None
        # (adapter name or None for the base, with a state input or not) -> the traced trunk
        self._trunks: dict[tuple[str | None, bool], TensorFn] = {}
        self._tracing = threading.Lock()  # forward passes may run on several threads at once

    @property
    def traced_parts(self) -> list[str]:
        """What currently runs traced: "encoder", "trunk" and/or "trunk+state" (of any adapter)."""
        parts = ["encoder"] if isinstance(self._encoder, torch.jit.ScriptModule) else []
        kinds = {
            with_state
            for (_, with_state), fn in self._trunks.items()
            if isinstance(fn, torch.jit.ScriptModule)
        }
        parts += ["trunk+state" if with_state else "trunk" for with_state in sorted(kinds)]
        return parts

    def has_trunk(self, adapter: str | None, with_state: bool) -> bool:
        """A trace of this adapter's trunk exists: it runs whatever adapter the module has active."""
        return self.enabled and isinstance(self._trunks.get((adapter, with_state)), torch.jit.ScriptModule)

    def encode(self, pixels: torch.Tensor) -> torch.Tensor:
        """float (B, 3, S, S) in [0, 1] -> unit-norm embeddings (B, D)."""
        if not self.enabled:
            return self._encoder_module(pixels)
        if self._encoder is None:
            with self._tracing:
                if self._encoder is None:
                    self._encoder = _trace(self._encoder_module, (pixels,), "encoder")
        return _run(self._encoder, (pixels,))

    def trunk(
        self,
        embeddings: torch.Tensor,
        instructions: torch.Tensor,
        states: torch.Tensor | None,
        adapter: str | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, D), (B, L), (B, state_dim) | None -> (logits (B, H, A, bins), h (B, hidden)), from the trace
        of `adapter`. A missing trace is made from the module as it is: the caller has `adapter` active."""
        inputs = (embeddings, instructions) if states is None else (embeddings, instructions, states)
        if not self.enabled:
            return self._trunk_module(*inputs)
        key = (adapter, states is not None)
        traced = self._trunks.get(key)
        if traced is None:
            with self._tracing:
                traced = self._trunks.get(key)
                if traced is None:
                    traced = self._trunks[key] = _trace(self._trunk_module, inputs, "trunk")
        return _run(traced, inputs)

    def forget_trunk(self) -> None:
        """The trunk's adapter layers were rebuilt (an adapter loaded or deleted): drop every trace. The
        caller makes sure no forward pass runs meanwhile (the policy's writer lock)."""
        with self._tracing:
            self._trunks.clear()


def _trace(module: nn.Module, example: tuple[torch.Tensor, ...], name: str) -> TensorFn:
    # Trace outside inference mode, from plain copies of the inputs: inference tensors may not be
    # recorded into a graph that later runs on ordinary ones.
    with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
        # The tracer warns about Python values it freezes; here they are sizes and flags that hold for
        # every batch (the tests check traced against eager at several batch sizes), and deprecation.
        warnings.simplefilter("ignore")
        plain = tuple(tensor.clone() for tensor in example)
        try:
            return torch.jit.trace(module, plain, check_trace=False)
        except Exception as exc:  # an unusual module keeps working, only slower under load
            logger.warning("the %s could not be traced, it runs eagerly: %s", name, exc)
            return module


class _Unoptimised:
    """`torch.jit.optimized_execution(False)` while any traced forward runs. The flag it sets is global:
    two threads entering and leaving the context manager each on their own would restore each other's."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running = 0
        self._context: Any = None

    def __enter__(self) -> None:
        with self._lock:
            if self._running == 0:
                self._context = torch.jit.optimized_execution(False)
                self._context.__enter__()
            self._running += 1

    def __exit__(self, *_: object) -> None:
        with self._lock:
            self._running -= 1
            if self._running == 0:
                self._context.__exit__(None, None, None)
                self._context = None


_UNOPTIMISED = _Unoptimised()


def _run(function: TensorFn, inputs: tuple[torch.Tensor, ...]) -> Any:
    if not isinstance(function, torch.jit.ScriptModule):
        return function(*inputs)
    with _UNOPTIMISED:
        return function(*inputs)
