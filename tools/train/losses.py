"""Whole-image matching loss (issue 16): cosine softmax with a temperature, the paper's
201-candidate term and negatives from the whole of image B.

Descriptors are L2-normalised per pixel (NUMERICS.md §12), so every score is a cosine and the
loss cannot be lowered by inflating a pixel's norm (which is what made raw inner products fail
over a whole image). Scores are ``cos / T``; ``T`` is fixed or learned (``log(1/T)`` is a
parameter of this module, trained by the model's optimizer and saved in the checkpoint).

Terms, each a softmax cross-entropy with the positive as class 0, averaged over source pixels:

- ``window`` (weight ``w_window``): the paper's 201 candidates of protocol.py — the rounded GT
  pixel and 200 negatives within ±radius of it. It teaches precise localisation (near-GT
  negatives are the hard ones).
- ``dense`` (weight ``w_dense``): each of up to ``dense_points`` source pixels of A against every
  pixel of a stride-``dense_stride`` grid of B. The positive is B's descriptor bilinearly sampled
  at the exact (float) GT and renormalised; grid pixels closer than ``dense_exclude`` px to the GT are
  left out (they are near-copies of the positive, not negatives). With ``batch_negatives`` the
  grids of the *other* pairs' B images are negatives too (all of them: another scene). It
  teaches what whole-image nearest neighbour needs: the true point must beat every pixel of B,
  not only those within ±32 px.
- ``distill`` (weight ``w_distill``, 0 unless a teacher is given): relational distillation from a
  larger trained model's normalised descriptors of the same images. Over the dense term's
  candidates (positive, B's grid, the other pairs' grids; the same exclusions), the student's
  softmax is pulled towards the teacher's by ``KL(teacher ‖ student)``, both at the loss's scale.
  The descriptors may differ in width: only the similarities are compared. It passes on which
  negatives look alike to a model that tells them apart better, which the one-hot terms cannot.
- ``fine`` (weight ``w_fine``, 0 by default; issue 35): pixel precision. For up to
  ``fine_points`` source pixels of each pair, every pixel of B within ±``fine_radius`` of the GT
  at stride 1 is a candidate, and the target is the exact GT's bilinear weights on its four
  neighbours (a soft label, so a GT between pixels does not punish the pixel next to it). The
  window term meets a neighbour 1–2 px off in ~5 % of its negatives and the dense term excludes
  them, so nothing else asks the descriptor to peak at the right pixel rather than next to it —
  which winner-take-all stereo (bad1 / bad2) and MMA@1 measure.
"""

from __future__ import annotations

import math
from typing import List, Optional, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


class MatchingLoss(nn.Module):
    def __init__(
        self,
        temperature: float = 0.07,
        learn_temperature: bool = False,
        w_window: float = 1.0,
        w_dense: float = 1.0,
        dense_stride: int = 4,
        dense_points: int = 256,
        dense_exclude: float = 3.0,
        batch_negatives: bool = True,
        max_scale: float = 100.0,
        inputs_normalized: bool = False,
        w_distill: float = 0.0,
        w_fine: float = 0.0,
        fine_radius: int = 3,
        fine_points: int = 256,
    ):
        super().__init__()
        if temperature <= 0:
            raise ValueError("temperature must be > 0")
        self.log_scale = nn.Parameter(torch.tensor(math.log(1.0 / temperature)), requires_grad=learn_temperature)
        self.w_window = w_window
        self.w_dense = w_dense
        self.dense_stride = dense_stride
        self.dense_points = dense_points
        self.dense_exclude = dense_exclude
        self.batch_negatives = batch_negatives
        self.max_scale = max_scale
        # True when the model ends in NUMERICS.md §12's normalisation (config "normalize").
        self.inputs_normalized = inputs_normalized
        self.w_distill = w_distill
        self.w_fine = w_fine
        self.fine_radius = fine_radius
        self.fine_points = fine_points

    @property
    def temperature(self) -> float:
        return float(1.0 / self.scale().detach())

    def scale(self) -> torch.Tensor:
        return self.log_scale.exp().clamp(max=self.max_scale)

    def forward(
        self,
        d1: torch.Tensor,
        d2: torch.Tensor,
        srcs: Sequence[np.ndarray],
        cands: Sequence[np.ndarray],
        gts: Sequence[np.ndarray],
        teacher: Optional[tuple] = None,
    ):
        """``d1``, ``d2``: ``[B, C, H, W]`` (normalised here); per pair ``src`` ``[P, 2]``,
        ``cand`` ``[P, K, 2]`` and the float GT ``gt`` ``[P, 2]`` (x, y in image 2);
        ``teacher``: the teacher's ``(t1, t2)`` for the distillation term (``[B, C', H, W]``,
        normalised here, no gradient), needed when ``w_distill`` > 0.

        Returns (loss, stats): stats has each term's value, the 201-candidate train top-1 and
        the dense term's top-1 (positive above every negative of the grid).
        """
        if not self.inputs_normalized:
            d1 = F.normalize(d1, dim=1)
            d2 = F.normalize(d2, dim=1)
        scale = self.scale()
        stats = {"temperature": float(1.0 / scale.detach())}
        total = d1.new_zeros(())

        # The paper's 201-candidate term (protocol.py), on cosines. Gathering whole rows of a
        # pixel-major copy is several times faster on a CPU than gathering channel-major.
        n, c, h, w = d2.shape
        rows1 = d1.permute(0, 2, 3, 1).reshape(n, h * w, c)
        rows2 = d2.permute(0, 2, 3, 1).reshape(n, h * w, c)
        z = []
        for b, (src, cand) in enumerate(zip(srcs, cands)):
            if len(src) == 0:
                continue
            a = rows1[b][torch.from_numpy(src[:, 1] * w + src[:, 0])]  # [P, C]
            cd = rows2[b][torch.from_numpy(cand[..., 1] * w + cand[..., 0])]  # [P, K, C]
            z.append(torch.bmm(cd, a.unsqueeze(2)).squeeze(2))
        z = torch.cat(z)
        stats["top1_201"] = float((z[:, 0] > z[:, 1:].max(dim=1).values).float().mean())
        if self.w_window > 0:
            lw = F.cross_entropy(scale * z, torch.zeros(len(z), dtype=torch.long))
            stats["loss_window"] = float(lw.detach())
            total = total + self.w_window * lw

        if self.w_dense > 0 or self.w_distill > 0:
            z, excluded = self._dense_logits(d1, d2, srcs, gts)
            # Mask after scaling: -inf·scale would give the temperature a NaN gradient.
            zs = (scale * z).masked_fill(excluded, float("-inf"))
        if self.w_dense > 0:
            ld = F.cross_entropy(zs, torch.zeros(len(z), dtype=torch.long))
            zm = z.masked_fill(excluded, float("-inf"))
            stats["loss_dense"] = float(ld.detach())
            stats["top1_dense"] = float((zm[:, 0] > zm[:, 1:].max(dim=1).values).float().mean())
            total = total + self.w_dense * ld
        if self.w_distill > 0:
            if teacher is None:
                raise ValueError("w_distill > 0 needs the teacher's descriptors")
            with torch.no_grad():
                t1, t2 = (F.normalize(t.detach(), dim=1) for t in teacher)
                zt, _ = self._dense_logits(t1, t2, srcs, gts)
                pt = F.softmax((scale.detach() * zt).masked_fill(excluded, float("-inf")), dim=1)
            # KL(pt ‖ ps) without the teacher's entropy (no gradient); 0·log 0 = 0 at the excluded.
            log_ps = F.log_softmax(zs, dim=1).masked_fill(excluded, 0.0)
            lkd = -(pt * log_ps).sum(1).mean() - float(torch.special.entr(pt).sum(1).mean())
            stats["loss_distill"] = float(lkd.detach())
            total = total + self.w_distill * lkd
        if self.w_fine > 0:
            z, target = self._fine_logits(d1, d2, srcs, gts)
            if len(z):
                lf = -(target * F.log_softmax(scale * z, dim=1)).sum(1).mean()
                stats["loss_fine"] = float(lf.detach())
                stats["top1_fine"] = float((z.argmax(1) == target.argmax(1)).float().mean())
                total = total + self.w_fine * lf
        return total, stats

    def _fine_logits(self, d1, d2, srcs, gts):
        """The fine term's cosines ``[sum P, (2r+1)²]`` over the stride-1 window around each
        GT's floor pixel and the bilinear soft targets; sources whose window leaves B are
        skipped."""
        n, c, h, w = d2.shape
        r = self.fine_radius
        oy, ox = torch.meshgrid(torch.arange(-r, r + 2), torch.arange(-r, r + 2), indexing="ij")
        oy, ox = oy.reshape(-1), ox.reshape(-1)  # offsets of a (2r+2)² block: the window around
        # both floor and floor+1, so the four bilinear neighbours are always inside it
        rows2 = d2.permute(0, 2, 3, 1).reshape(n, h * w, c)
        logits, targets = [], []
        for b, (src, gt) in enumerate(zip(srcs, gts)):
            p = min(len(src), self.fine_points)
            if p == 0:
                continue
            q = torch.from_numpy(np.asarray(gt[:p], np.float64))
            fx, fy = torch.floor(q[:, 0]), torch.floor(q[:, 1])
            ok = (fx - r >= 0) & (fx + r + 1 <= w - 1) & (fy - r >= 0) & (fy + r + 1 <= h - 1)
            if not bool(ok.any()):
                continue
            s = torch.from_numpy(src[:p])[ok]
            fx, fy, q = fx[ok].long(), fy[ok].long(), q[ok]
            a = d1[b][:, s[:, 1], s[:, 0]].t()  # [P, C]
            idx = (fy[:, None] + oy[None]) * w + (fx[:, None] + ox[None])  # [P, K]
            cand = rows2[b][idx]  # [P, K, C]
            logits.append(torch.bmm(cand, a.unsqueeze(2)).squeeze(2))
            tx, ty = (q[:, 0] - fx).float(), (q[:, 1] - fy).float()
            t = torch.zeros(len(q), len(oy))
            k0 = (r * (2 * r + 2) + r)  # offset (0, 0) in the block
            for dy, dx, wgt in ((0, 0, (1 - tx) * (1 - ty)), (0, 1, tx * (1 - ty)), (1, 0, (1 - tx) * ty), (1, 1, tx * ty)):
                t[:, k0 + dy * (2 * r + 2) + dx] = wgt
            targets.append(t)
        if not logits:
            return d1.new_zeros((0, 1)), d1.new_zeros((0, 1))
        return torch.cat(logits), torch.cat(targets)

    def _dense_logits(self, d1, d2, srcs, gts):
        """The dense term's cosines ``[sum P, 1 + G (+ (B-1) G)]``, positive first, and the mask
        of the grid pixels it leaves out (too close to the GT to be negatives)."""
        n, c, h, w = d2.shape
        st = self.dense_stride
        gy = torch.arange(0, h, st)
        gx = torch.arange(0, w, st)
        grid = d2[:, :, ::st, ::st]  # [B, C, gh, gw]
        gh, gw = grid.shape[-2:]
        grid_flat = grid.reshape(n, c, gh * gw)  # [B, C, G]
        yy = gy[:, None].expand(gh, gw).reshape(-1).float()
        xx = gx[None, :].expand(gh, gw).reshape(-1).float()
        logits, keep_masks = [], []
        for b, (src, gt) in enumerate(zip(srcs, gts)):
            p = min(len(src), self.dense_points)
            if p == 0:
                continue
            s = torch.from_numpy(src[:p])
            q = torch.from_numpy(gt[:p].astype(np.float32))  # [P, 2] float x, y
            a = d1[b][:, s[:, 1], s[:, 0]].t()  # [P, C]
            # Positive: bilinear (align_corners=True maps pixel centres to integer coordinates).
            g = torch.stack([q[:, 0] / max(w - 1, 1) * 2 - 1, q[:, 1] / max(h - 1, 1) * 2 - 1], -1)
            pos = F.grid_sample(d2[b : b + 1], g.view(1, 1, p, 2), mode="bilinear", align_corners=True)
            pos = F.normalize(pos.view(c, p).t(), dim=1)  # [P, C]
            lp = (a * pos).sum(1, keepdim=True)  # [P, 1]
            own = a @ grid_flat[b]  # [P, G]
            dist2 = (xx[None] - q[:, :1]) ** 2 + (yy[None] - q[:, 1:]) ** 2
            parts, masks = [lp, own], [torch.zeros_like(lp, dtype=torch.bool), dist2 < self.dense_exclude**2]
            if self.batch_negatives and n > 1:
                others = torch.cat([grid_flat[o] for o in range(n) if o != b], dim=1)  # [C, (B-1)G]
                parts.append(a @ others)
                masks.append(torch.zeros(p, others.shape[1], dtype=torch.bool))
            logits.append(torch.cat(parts, dim=1))
            keep_masks.append(torch.cat(masks, dim=1))
        return torch.cat(logits), torch.cat(keep_masks)
