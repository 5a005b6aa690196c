"""The weights' exponential moving average: the decay at a step, its update, and the weights
swapped in for a while (checkpoints, validation and the artifact hold the EMA when it is on)."""

from __future__ import annotations

import dataclasses

import torch


@dataclasses.dataclass(frozen=True)
class EMAPairs:
    """The EMA's tensors paired with the net's that move: the trained parameters (a frozen one
    keeps its initial copy), the float buffers (lerped) and the others (copied). Paired once:
    the net's tensors keep their identity through training (``load_state_dict`` and resuming
    copy into them)."""

    averaged: list[torch.Tensor]
    current: list[torch.Tensor]
    float_buffers: list[tuple[torch.Tensor, torch.Tensor]]
    other_buffers: list[tuple[torch.Tensor, torch.Tensor]]

    @classmethod
    def of(cls, ema: dict[str, torch.Tensor], net: torch.nn.Module) -> EMAPairs:
        params = [(ema[k], p.detach()) for k, p in net.named_parameters()
                  if p.requires_grad and k in ema]
        buffers = [(ema[k], b) for k, b in net.named_buffers() if k in ema]
        return cls([e for e, _ in params], [p for _, p in params],
                   [(e, b) for e, b in buffers if b.dtype.is_floating_point],
                   [(e, b) for e, b in buffers if not b.dtype.is_floating_point])

    @torch.no_grad()
    def update(self, decay: float) -> None:
        """ema ← decay · ema + (1 − decay) · weights."""
        if self.averaged:
            torch._foreach_lerp_(self.averaged, self.current, 1.0 - decay)
        for e, b in self.float_buffers:
            e.lerp_(b, 1.0 - decay)
        for e, b in self.other_buffers:
            e.copy_(b)


def update_ema(ema: dict[str, torch.Tensor], net: torch.nn.Module, decay: float) -> None:
    """ema ← decay · ema + (1 − decay) · weights, for every float tensor of the state dict that
    can change (:class:`EMAPairs`)."""
    EMAPairs.of(ema, net).update(decay)


def ema_decay(step: int, decay: float) -> float:
    """The EMA decay at optimizer step ``step`` (from 0): min(decay, (1 + t) / (10 + t)), so the
    average does not remember the random initialisation for long (as timm / diffusers)."""
    return min(decay, (1.0 + step) / (10.0 + step))


class swapped_in:
    """Within the block, ``net`` holds ``state`` (e.g. the EMA weights); restored after."""

    def __init__(self, net: torch.nn.Module, state: dict[str, torch.Tensor] | None):
        self.net, self.state = net, state

    def __enter__(self):
        if self.state is not None:
            self._saved = {k: v.detach().clone() for k, v in self.net.state_dict().items()}
            self.net.load_state_dict(self.state)
        return self.net

    def __exit__(self, *exc) -> None:
        if self.state is not None:
            self.net.load_state_dict(self._saved)
