r"""Interval arithmetic in forward mode: bounds of quantities and of their gradients over boxes.

:class:`Bounds` carries, for B boxes of n coordinates, the interval of each of k quantities
and the interval of its gradient in the coordinates, through linear layers in centre-radius
form, tanh, sin, cos, products, squares, square roots and reciprocals (the chain and product
rules on intervals). Every result is in float64 and widened outward by :data:`ROUNDING`
times its magnitude, so that rounding cannot make a bound false. The verifier
(:mod:`solvers.certify`) bounds a barrier and its Lie derivatives with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

ROUNDING = 1e-12
"""The relative outward widening of every bound: far above float64's unit roundoff
(1.1e-16) times the operations of a layer, far below any margin a certificate rests on."""


def widen(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """[lo, hi] widened outward by ROUNDING times each end's magnitude (and 1)."""
    return lo - ROUNDING * (lo.abs() + 1), hi + ROUNDING * (hi.abs() + 1)


def product(alo, ahi, blo, bhi):
    """The interval of a * b for a in [alo, ahi], b in [blo, bhi] (elementwise)."""
    p = torch.stack([alo * blo, alo * bhi, ahi * blo, ahi * bhi])
    return p.amin(0), p.amax(0)


def tanh_slope(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The range of tanh' = 1 - tanh^2 over [lo, hi]: least farthest from 0, most nearest."""
    straddles = (lo <= 0) & (hi >= 0)
    near = torch.where(straddles, 0.0, torch.minimum(lo.abs(), hi.abs()))
    far = torch.maximum(lo.abs(), hi.abs())
    return 1 - far.tanh() ** 2, 1 - near.tanh() ** 2


def interval_dot(alo, ahi, blo, bhi) -> tuple[torch.Tensor, torch.Tensor]:
    """The interval of sum_k a_k b_k over the last axis, widened outward (a, b broadcast)."""
    lo, hi = product(alo, ahi, blo, bhi)
    size = ROUNDING * (torch.maximum(lo.abs(), hi.abs()).sum(-1) + 1)  # the terms may cancel
    return lo.sum(-1) - size, hi.sum(-1) + size


@dataclass
class Bounds:
    """Intervals of k quantities over B boxes and of their gradients in the n coordinates.

    ``lo``, ``hi`` [B, k]; ``glo``, ``ghi`` [B, k, n].
    """

    __array_ufunc__ = None  # a NumPy number times Bounds defers to Bounds.__rmul__
    lo: torch.Tensor
    hi: torch.Tensor
    glo: torch.Tensor
    ghi: torch.Tensor

    @classmethod
    def of_box(cls, lo: torch.Tensor, hi: torch.Tensor) -> Bounds:
        """The coordinates themselves over boxes [B, n]: their gradient is the identity."""
        eye = torch.eye(lo.shape[1], dtype=lo.dtype).expand(lo.shape[0], -1, -1)
        return cls(lo, hi, eye, eye)

    def _make(self, lo, hi, glo, ghi) -> Bounds:
        lo, hi = widen(lo, hi)
        glo, ghi = widen(glo, ghi)
        return Bounds(lo, hi, glo, ghi)

    def __getitem__(self, index) -> Bounds:
        return Bounds(self.lo[:, index], self.hi[:, index], self.glo[:, index], self.ghi[:, index])

    def linear(self, weight: torch.Tensor, bias: torch.Tensor | None = None) -> Bounds:
        """W x + b in centre-radius form: W c +- |W| r, for the values and the gradients."""
        c, r = (self.lo + self.hi) / 2, (self.hi - self.lo) / 2
        gc, gr = (self.glo + self.ghi) / 2, (self.ghi - self.glo) / 2
        value, width = c @ weight.T, r @ weight.abs().T
        # the products' rounding is relative to the sum of their magnitudes, not to the
        # (possibly cancelled) result: widen by that
        width = width + ROUNDING * (c.abs() @ weight.abs().T + width)
        if bias is not None:
            value = value + bias
        grad = torch.einsum("ok,bkn->bon", weight, gc)
        gwidth = torch.einsum("ok,bkn->bon", weight.abs(), gr)
        gwidth = gwidth + ROUNDING * (torch.einsum("ok,bkn->bon", weight.abs(), gc.abs()) + gwidth)
        return self._make(value - width, value + width, grad - gwidth, grad + gwidth)

    def scale(self, factor: torch.Tensor) -> Bounds:
        """Each quantity times a constant (a diagonal linear map)."""
        return self.linear(torch.diag(factor))

    def _chain(self, lo, hi, dlo, dhi) -> Bounds:
        """f(x) with f(x) in [lo, hi] and f'(x) in [dlo, dhi]: gradient f'(x) grad x."""
        glo, ghi = product(dlo[..., None], dhi[..., None], self.glo, self.ghi)
        return self._make(lo, hi, glo, ghi)

    def tanh(self) -> Bounds:
        """tanh, monotone; its derivative 1 - tanh^2 is largest nearest 0 (:func:`tanh_slope`)."""
        return self._chain(self.lo.tanh(), self.hi.tanh(), *tanh_slope(self.lo, self.hi))

    def capped(self, cap: float) -> Bounds:
        """x where x <= 0, cap tanh(x / cap) where x > 0: monotone, derivative in (0, 1].

        The derivative, sech^2(x / cap) on the positive side, is largest nearest 0.
        """
        def g(x):
            return torch.where(x > 0, cap * torch.tanh(x / cap), x)

        def slope(x):
            return 1 - torch.tanh(x.clamp(min=0) / cap).square()

        return self._chain(g(self.lo), g(self.hi), slope(self.hi), slope(self.lo))

    def square(self) -> Bounds:
        """x^2; derivative 2x."""
        straddles = (self.lo <= 0) & (self.hi >= 0)
        small = torch.where(straddles, 0.0, torch.minimum(self.lo**2, self.hi**2))
        big = torch.maximum(self.lo**2, self.hi**2)
        return self._chain(small, big, 2 * self.lo, 2 * self.hi)

    def at_least(self, floor: float) -> Bounds:
        """The same quantities known to be at least ``floor`` (their lower bounds raised)."""
        return Bounds(torch.clamp(self.lo, min=floor), self.hi, self.glo, self.ghi)

    def floored(self, floor: float) -> Bounds:
        """max(x, floor): its derivative is x's where x > floor, 0 where below."""
        below, across = self.hi <= floor, self.lo < floor
        zero = torch.zeros_like(self.glo)
        glo = torch.where(below[..., None], zero, torch.where(across[..., None],
                          self.glo.clamp(max=0), self.glo))  # fmt: skip
        ghi = torch.where(below[..., None], zero, torch.where(across[..., None],
                          self.ghi.clamp(min=0), self.ghi))  # fmt: skip
        return Bounds(self.lo.clamp(min=floor), self.hi.clamp(min=floor), glo, ghi)

    def within(self, low: float, high: float) -> Bounds:
        """The same quantities known to lie in [low, high] (e.g. a unit vector's components)."""
        return Bounds(torch.clamp(self.lo, min=low), torch.clamp(self.hi, max=high), self.glo,
                      self.ghi)  # fmt: skip

    def sqrt(self) -> Bounds:
        """sqrt of a positive quantity; derivative 1 / (2 sqrt x), largest at the low end."""
        if (self.lo <= 0).any():
            raise ValueError("sqrt of an interval that reaches 0 has no bounded derivative")
        root_lo, root_hi = self.lo.sqrt(), self.hi.sqrt()
        return self._chain(root_lo, root_hi, 0.5 / root_hi, 0.5 / root_lo)

    def reciprocal(self) -> Bounds:
        """1 / x of a positive quantity; derivative -1 / x^2."""
        if (self.lo <= 0).any():
            raise ValueError("the reciprocal of an interval that reaches 0 is unbounded")
        return self._chain(1 / self.hi, 1 / self.lo, -1 / self.lo**2, -1 / self.hi**2)

    def sin(self) -> Bounds:
        """sin; derivative cos (each a range with its peaks and troughs, :func:`_sin_range`)."""
        slo, shi = _sin_range(self.lo, self.hi)
        clo, chi = _sin_range(self.lo + math.pi / 2, self.hi + math.pi / 2)
        return self._chain(slo, shi, clo, chi)

    def cos(self) -> Bounds:
        """cos = sin(x + pi / 2); derivative -sin."""
        slo, shi = _sin_range(self.lo, self.hi)
        clo, chi = _sin_range(self.lo + math.pi / 2, self.hi + math.pi / 2)
        return self._chain(clo, chi, -shi, -slo)

    def __add__(self, other: Bounds | float) -> Bounds:
        if not isinstance(other, Bounds):
            return self._make(self.lo + other, self.hi + other, self.glo, self.ghi)
        return self._make(self.lo + other.lo, self.hi + other.hi, self.glo + other.glo,
                          self.ghi + other.ghi)  # fmt: skip

    __radd__ = __add__

    def __neg__(self) -> Bounds:
        return Bounds(-self.hi, -self.lo, -self.ghi, -self.glo)

    def __sub__(self, other: Bounds | float) -> Bounds:
        return self + (-other)

    def __rsub__(self, other: float) -> Bounds:
        return -self + other

    def __mul__(self, other: Bounds | float) -> Bounds:
        """x y; gradient x grad y + y grad x (a number: each end and gradient scaled)."""
        if not isinstance(other, Bounds):
            c = float(other)
            lo, hi = (self.lo * c, self.hi * c) if c >= 0 else (self.hi * c, self.lo * c)
            glo, ghi = (self.glo * c, self.ghi * c) if c >= 0 else (self.ghi * c, self.glo * c)
            return self._make(lo, hi, glo, ghi)
        lo, hi = product(self.lo, self.hi, other.lo, other.hi)
        a = product(self.lo[..., None], self.hi[..., None], other.glo, other.ghi)
        b = product(other.lo[..., None], other.hi[..., None], self.glo, self.ghi)
        return self._make(lo, hi, a[0] + b[0], a[1] + b[1])

    __rmul__ = __mul__

    def sum(self) -> Bounds:
        """The sum of the k quantities (one quantity)."""
        return self._make(self.lo.sum(1, keepdim=True), self.hi.sum(1, keepdim=True),
                          self.glo.sum(1, keepdim=True), self.ghi.sum(1, keepdim=True))  # fmt: skip


def _sin_range(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The range of sin over [lo, hi].

    Its ends' values, 1 where a peak pi/2 + 2 k pi lies inside and -1 where a trough does
    (a turning point just missed by rounding is within ROUNDING of an end's value).
    """
    ends = torch.stack([lo.sin(), hi.sin()])
    low, high = ends.min(0).values, ends.max(0).values
    turn = 2 * math.pi

    def inside(x0: float) -> torch.Tensor:
        return torch.floor((hi - x0) / turn) >= torch.ceil((lo - x0) / turn)

    return torch.where(inside(-math.pi / 2), -1.0, low), torch.where(inside(math.pi / 2), 1.0, high)


def cat(parts: list[Bounds]) -> Bounds:
    """The quantities of ``parts`` side by side."""
    fields = ("lo", "hi", "glo", "ghi")
    return Bounds(*(torch.cat([getattr(p, k) for p in parts], 1) for k in fields))
