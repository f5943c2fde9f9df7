"""Small ReLU MLPs with hand-written backpropagation, and Adam over one flat vector.

TD3's networks (20 -> 100 -> 100 -> 1) are so small that an update costs per-call
overhead, not arithmetic: with autograd and `torch.optim` one TD3 update took ~1.8 ms
on these machines, most of it in the autograd engine and the optimiser's bookkeeping
(and torch's `_foreach` kernels are a per-tensor loop on the CPU).  Here each network
keeps all its weights in one flat tensor (layers are views into it), its gradient in
another, so that

- a forward pass is one `baddbmm` per layer, for any number of ensemble members at once
  (the twin critics are one module; REDQ-style ensembles are the same code),
- a backward pass is three matmul-sized calls per layer, written straight into the
  flat gradient (tested against autograd in `tests/test_td3.py`),
- Adam and the target networks' Polyak step are a handful of calls on one vector each.
"""

from __future__ import annotations

import math

import torch

_relu_backward = torch.ops.aten.threshold_backward   # grad where activation > 0, else 0; one call


class BatchedMLP:
    """`members` independent MLPs of the same shape evaluated together.

    Layer i has weight (members, n_in, n_out) and bias (members, 1, n_out); hidden layers
    use ReLU, the output is linear or tanh.  Inputs are (batch, n_in), shared by every
    member, or (members, batch, n_in); outputs are (members, batch, n_out).
    """

    def __init__(self, sizes: list[int], members: int = 1, output: str = "linear",
                 generator: torch.Generator | None = None):
        if output not in ("linear", "tanh"):
            raise ValueError(f"output must be linear or tanh, got {output!r}")
        self.sizes, self.members, self.output = list(sizes), members, output
        shapes = []
        for n_in, n_out in zip(sizes[:-1], sizes[1:]):
            shapes += [(members, n_in, n_out), (members, 1, n_out)]
        self.params = torch.empty(sum(math.prod(s) for s in shapes))
        self.grad = torch.zeros_like(self.params)
        self.weights, self.biases = self._views(self.params, shapes)
        self.grad_weights, self.grad_biases = self._views(self.grad, shapes)
        for w, b in zip(self.weights, self.biases):   # nn.Linear's default: U(-1/sqrt(n_in), ..)
            bound = 1.0 / math.sqrt(w.shape[1])
            w.uniform_(-bound, bound, generator=generator)
            b.uniform_(-bound, bound, generator=generator)
        self._acts: list[torch.Tensor] = []
        self._out: torch.Tensor | None = None

    @staticmethod
    def _views(flat: torch.Tensor, shapes) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        views = [part.view(s) for part, s in zip(flat.split([math.prod(s) for s in shapes]), shapes)]
        return views[0::2], views[1::2]

    def clone(self) -> "BatchedMLP":
        twin = BatchedMLP(self.sizes, self.members, self.output)
        twin.params.copy_(self.params)
        return twin

    def forward(self, x: torch.Tensor, members: int | None = None) -> torch.Tensor:
        """Evaluate the first `members` members (all by default), keeping what
        `backward` needs."""
        n = self.members if members is None else members
        if x.dim() == 2:
            x = x.expand(n, -1, -1)
        acts = [x]
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if n < self.members:
                w, b = w[:n], b[:n]
            x = torch.baddbmm(b, x, w)
            if i < last:
                x.clamp_(min=0.0)                       # ReLU in place
                acts.append(x)
        if self.output == "tanh":
            x = x.tanh_()
        self._acts, self._out = acts, x
        return x

    __call__ = forward

    def backward(self, d_out: torch.Tensor, weights: bool = True, inputs: bool = False) -> torch.Tensor | None:
        """Backpropagate dLoss/d(output) from the last `forward`.

        weights: write dLoss/d(params) into `self.grad` (members not evaluated get 0).
        inputs:  return dLoss/d(input), (members, batch, n_in).
        """
        d = d_out * (1.0 - self._out * self._out) if self.output == "tanh" else d_out
        n = d.shape[0]
        part = n < self.members
        if weights and part:
            self.grad.zero_()
        for i in range(len(self.weights) - 1, -1, -1):
            a = self._acts[i]
            w = self.weights[i][:n] if part else self.weights[i]
            if weights:
                gw, gb = self.grad_weights[i], self.grad_biases[i]
                if part:
                    gw, gb = gw[:n], gb[:n]
                torch.bmm(a.transpose(1, 2), d, out=gw)
                torch.sum(d, dim=1, keepdim=True, out=gb)
            if i > 0:
                d = _relu_backward(torch.bmm(d, w.transpose(1, 2)), a, 0.0)   # through the ReLU
            elif inputs:
                return torch.bmm(d, w.transpose(1, 2))
        return None


class Adam:
    """Adam (Kingma & Ba 2015) on one flat parameter vector; the same arithmetic as
    `torch.optim.Adam` (bias-corrected, eps outside the square root)."""

    def __init__(self, params: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, self.betas, self.eps = params, lr, betas, eps
        self.m, self.v = torch.zeros_like(params), torch.zeros_like(params)     # first and second moments
        self._denom = torch.empty_like(params)
        self.t = 0

    def step(self, grad: torch.Tensor) -> None:
        b1, b2 = self.betas
        self.t += 1
        c1, c2 = 1.0 - b1 ** self.t, 1.0 - b2 ** self.t
        self.m.lerp_(grad, 1.0 - b1)                            # m <- b1 m + (1 - b1) g
        self.v.mul_(b2).addcmul_(grad, grad, value=1.0 - b2)    # v <- b2 v + (1 - b2) g^2
        torch.sqrt(self.v, out=self._denom).div_(math.sqrt(c2)).add_(self.eps)
        self.params.addcdiv_(self.m, self._denom, value=-self.lr / c1)

    def state_dict(self) -> dict:
        return {"m": self.m.clone(), "v": self.v.clone(), "t": self.t}

    def load_state_dict(self, state: dict) -> None:
        self.m.copy_(state["m"])
        self.v.copy_(state["v"])
        self.t = int(state["t"])
