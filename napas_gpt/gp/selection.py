r"""Choosing the M inducing points of the sparse predictors (all in standardised z).

Four methods, all seeded (the same seed gives the same points) and returning M distinct
points:

``random_best_of``
    The paper's heuristic (Section 4): draw ``n_candidates`` random M-subsets of the
    training points, build each one's SR predictor with the exact model's
    hyperparameters, keep the subset with the best BFR on a *selection split* -- data
    distinct from the validation set, so the reported validation BFR was not selected on.
    Screening is batched: :math:`K_{XX}`, :math:`P = K_{XX}^2`, :math:`K_{XX}\mathbf y`
    and :math:`K_{X,\mathrm{sel}}` are formed once, and a candidate ``S`` only gathers
    :math:`P_{SS} + s^2 K_{SS}` and solves one M x M Cholesky system (the SR normal
    equations :math:`(K_{SX}K_{XS} + s^2 K_{SS})\mathbf w = K_{SX}\mathbf y`): O(M^3) per
    candidate instead of O(N M^2). The normal equations square the conditioning, so the
    ``top_k`` best screened subsets are re-fitted with the stable
    :class:`~napas_gpt.gp.sparse.SubsetOfRegressors` factorisation and the best of those
    (by the stable score) is returned.
``greedy``
    Pivoted Cholesky of the noise-free :math:`K_{XX}`: each step takes the training point
    with the largest residual prior variance :math:`K_{ii} - Q_{ii}` given the points
    already chosen (O(N M^2), only M kernel columns are formed). Deterministic; ties go
    to the lowest index.
``kmeans``
    Seeded k-means++ / Lloyd on :math:`u = z / \lambda_{\mathrm{rbf}}` (standardised
    inputs divided by the RBF lengthscales, so a unit of distance is one lengthscale in
    every dimension: the long-lengthscale pose inputs hardly count and x, y dominate, as
    they do in the kernel). Each centre is then snapped to the nearest not-yet-used
    training point (closest pairs first), so the result is a subset of the data and can
    be exported with the data's exact coordinates.
``sgpr``
    Inducing locations optimised by SGPR (Titsias' bound, :class:`~napas_gpt.gp.sparse.
    SparseGPR`), started from the ``kmeans`` points (or ``sgpr_init``); not a subset.
    The trained SGPR is returned too (its hyperparameters are learned as well).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from napas_gpt.errors import NapasError
from napas_gpt.gp.metrics import best_fit_ratio
from napas_gpt.gp.models import DTYPE, DisturbanceGP
from napas_gpt.gp.sparse import SparseGPR, SubsetOfRegressors, check_num_inducing, fit_sgpr
from napas_gpt.progress import progress_bar
from napas_gpt.threads import torch_threads

__all__ = ["SELECTION_METHODS", "SelectionResult", "select_inducing", "sr_score"]

SELECTION_METHODS: tuple[str, ...] = ("random_best_of", "greedy", "kmeans", "sgpr")
#: A selection split: physical inputs (B x 8) and targets (B,).
_SplitData = tuple[np.ndarray, np.ndarray]


@dataclass
class SelectionResult:
    """Outcome of :func:`select_inducing`: ``points`` (M x 8, standardised like
    ``model.train_z``), the ``method``, ``seconds`` of the selection itself (not the
    scoring), ``score`` (:func:`sr_score` on the selection split; None without one),
    ``indices`` (M,) into the training points (None for ``sgpr``, whose points move), the
    trained ``sgpr`` (method ``sgpr`` only) and method-specific ``info``."""

    points: Tensor
    method: str
    seconds: float
    score: float | None = None
    indices: np.ndarray | None = None
    sgpr: SparseGPR | None = None
    info: dict[str, Any] = field(default_factory=dict)


def sr_score(model: DisturbanceGP, points: Tensor, w: np.ndarray, y: np.ndarray) -> float:
    """BFR (%) on (w, y) of the SR predictor with ``points`` and ``model``'s hyperparameters."""
    sr = SubsetOfRegressors.from_exact(model, points, share=True)
    return best_fit_ratio(y, sr.predict(w))


def select_inducing(
    method: str,
    model: DisturbanceGP,
    M: int,
    *,
    seed: int,
    selection_w: np.ndarray | Tensor | None = None,
    selection_y: np.ndarray | Tensor | None = None,
    n_candidates: int = 1000,
    progress: bool = True,
    top_k: int = 5,
    batch_size: int = 32,
    kmeans_iter: int = 50,
    sgpr_iter: int = 300,
    sgpr_lr: float = 0.01,
    sgpr_init: str = "kmeans",
) -> SelectionResult:
    """Choose M inducing points for ``model`` (a trained :class:`DisturbanceGP`).

    ``model`` supplies training inputs, hyperparameters and noise (not modified);
    ``1 <= M <= N``; ``seed`` seeds every random choice (greedy needs none). The selection
    split ``selection_w`` (physical, B x 8) / ``selection_y`` -- never the validation data
    -- is required by ``random_best_of`` (with ``n_candidates`` subsets, screened
    ``batch_size`` at a time, the ``top_k`` best re-fitted stably) and otherwise only gives
    :attr:`SelectionResult.score`. ``kmeans_iter``: maximum Lloyd iterations;
    ``sgpr_iter``, ``sgpr_lr``, ``sgpr_init``: SGPR Adam steps, rate and starting method.

    Raises:
        NapasError: unknown method, M out of range, missing/bad selection split.
    """
    if method not in SELECTION_METHODS:
        raise NapasError(
            f"unknown selection method {method!r}; valid: {', '.join(SELECTION_METHODS)}"
        )
    n = model.train_z.shape[0]
    M = check_num_inducing(M, n)
    sel = _selection_split(selection_w, selection_y)
    if method == "random_best_of" and sel is None:
        raise NapasError(
            "selection random_best_of needs a selection split (selection_w, selection_y) "
            "of points outside the training subset and the validation repetition"
        )
    model.eval()
    t0 = time.perf_counter()
    if method == "sgpr":
        if sgpr_init == "sgpr":
            raise NapasError("sgpr_init must be a non-sgpr selection method")
        init = select_inducing(
            sgpr_init,
            model,
            M,
            seed=seed,
            selection_w=selection_w,
            selection_y=selection_y,
            n_candidates=n_candidates,
            progress=progress,
            top_k=top_k,
            batch_size=batch_size,
            kmeans_iter=kmeans_iter,
        )
        result = _trained_sgpr(model, init, seed, sgpr_iter, sgpr_lr, progress)
    else:
        with torch.no_grad():
            if method == "random_best_of":
                assert sel is not None
                result = _random_best_of(
                    model, M, seed, sel, n_candidates, progress, top_k, batch_size
                )
            else:
                if method == "greedy":
                    idx = _pivoted_cholesky(model, M)
                else:
                    idx = _kmeans_snap(model, M, seed, kmeans_iter)
                result = SelectionResult(model.train_z[idx].clone(), method, 0.0, indices=idx)
    result.seconds = time.perf_counter() - t0
    if result.score is None and sel is not None:
        result.score = sr_score(model, result.points, *sel)
    return result


def _trained_sgpr(
    model: DisturbanceGP, init: SelectionResult, seed: int, iters: int, lr: float, progress: bool
) -> SelectionResult:
    """SGPR started at ``init``'s points with ``model``'s hyperparameters, ``iters`` Adam
    steps at rate ``lr`` on Titsias' bound (seeded with ``seed``)."""
    sgpr = SparseGPR.from_exact(model, init.points)
    torch.manual_seed(seed)
    history, _ = fit_sgpr(sgpr, iters, lr, progress=progress)
    return SelectionResult(
        sgpr.inducing_z.detach().clone(),
        "sgpr",
        0.0,
        sgpr=sgpr,
        info={
            "init": init.method,
            "init_score": init.score,
            "bound_history": history,
            "loss_first": history[0] if history else None,
            "loss_last": history[-1] if history else None,
            "sgpr_iter": iters,
        },
    )


def _selection_split(
    w: np.ndarray | Tensor | None, y: np.ndarray | Tensor | None
) -> _SplitData | None:
    if w is None and y is None:
        return None
    if w is None or y is None:
        raise NapasError("give both selection_w and selection_y (or neither)")
    w = np.asarray(w.detach().cpu() if isinstance(w, Tensor) else w, dtype=np.float64)
    y = np.asarray(y.detach().cpu() if isinstance(y, Tensor) else y, dtype=np.float64).reshape(-1)
    if w.ndim != 2 or w.shape[1] != 8 or w.shape[0] != y.shape[0] or w.shape[0] < 2:
        raise NapasError(
            f"selection split must be B x 8 inputs and B targets (B >= 2), got {w.shape} and {y.shape}"
        )
    if not (np.isfinite(w).all() and np.isfinite(y).all()):
        raise NapasError("selection split contains NaN/Inf")
    return w, y


# ---------------------------------------------------------------------- random_best_of
_SCREEN_JITTER: tuple[float, ...] = (0.0, 1e-12, 1e-10, 1e-8)


def _random_best_of(
    model: DisturbanceGP,
    M: int,
    seed: int,
    sel: _SplitData,
    n_candidates: int,
    progress: bool,
    top_k: int,
    batch_size: int,
) -> SelectionResult:
    if n_candidates < 1:
        raise NapasError(f"n_candidates must be >= 1, got {n_candidates}")
    n = model.train_z.shape[0]
    # Candidates are drawn up front, one randperm each, so they do not depend on batch_size.
    g = torch.Generator().manual_seed(int(seed))
    cand = torch.stack([torch.randperm(n, generator=g)[:M] for _ in range(n_candidates)])
    scores = _screened_scores(model, cand, sel, progress, batch_size)
    if not bool(torch.isfinite(scores).any()):
        raise NapasError(
            "random_best_of: no candidate subset gave a solvable SR system; check the "
            "hyperparameters and the data for duplicated rows"
        )
    best_idx, best_score, refit = _stable_refit(model, cand, scores, top_k, sel)
    finite = scores[torch.isfinite(scores)]
    return SelectionResult(
        model.train_z[best_idx].clone(),
        "random_best_of",
        0.0,
        score=float(best_score),
        indices=best_idx.numpy(),
        info={
            "n_candidates": n_candidates,
            "n_failed": int(n_candidates - finite.numel()),
            "screened_best": float(finite.max()),
            "screened_median": float(finite.median()),
            "screened_worst": float(finite.min()),
            "refit": refit,
        },
    )


def _screened_scores(
    model: DisturbanceGP, cand: Tensor, sel: _SplitData, progress: bool, batch_size: int
) -> Tensor:
    """BFR (%) on the selection split of the SR predictor of each candidate subset (the
    rows of ``cand``), from the normal equations (module docstring) ``batch_size`` at a
    time; -inf where the system could not be solved."""
    x, y = model.train_z, model.train_y_centered
    n, M = x.shape[0], cand.shape[1]
    sel_w, sel_y = sel
    s2 = model.noise_variance()
    K = model.kernel_matrix(x)
    Ky = K @ y
    # The whole normal matrix K_XX^2 + s^2 K_XX once (O(N^3)), so each candidate is one
    # M x M gather + Cholesky (O(M^3)).
    normal = (K @ K).add_(K, alpha=float(s2))
    del K
    flat = normal.view(-1)
    # Rows = training points, so a candidate gathers an M x B block by one index.
    K_xs = model.kernel_matrix(x, model.standardize(sel_w))
    ys = torch.as_tensor(sel_y, dtype=DTYPE) - model.output_mean
    denom = float((ys - ys.mean()).norm())
    scores = torch.full((cand.shape[0],), -torch.inf, dtype=DTYPE)
    scale = float(normal.diagonal().mean())
    with torch_threads(1):  # batched small Cholesky factorisations
        bar = progress_bar(
            range(0, cand.shape[0], batch_size), desc=f"random_best_of M={M}", enabled=progress
        )
        for start in bar:
            idx = cand[start : start + batch_size]
            # take() on linear indices is ~2x faster than 2-D advanced indexing.
            G = flat.take(idx[:, :, None] * n + idx[:, None, :])
            w, failed = _jittered_cholesky_solve(G, Ky[idx].unsqueeze(-1), scale)
            pred = torch.einsum("bms,bm->bs", K_xs[idx], w.squeeze(-1))
            resid = (ys - pred).norm(dim=-1)
            sc = 100.0 * (1.0 - resid / denom)
            sc[failed] = -torch.inf
            sc[~torch.isfinite(sc)] = -torch.inf
            scores[start : start + idx.shape[0]] = sc
        bar.close()
    return scores


def _jittered_cholesky_solve(G: Tensor, b: Tensor, scale: float) -> tuple[Tensor, Tensor]:
    """Solve the batched SPD systems ``G w = b`` by Cholesky; returns ``w`` and the mask of
    the systems no factorisation succeeded for."""
    w = torch.empty_like(b)
    todo = torch.ones(G.shape[0], dtype=torch.bool)
    eye = torch.eye(G.shape[-1], dtype=DTYPE)
    # A failed factorisation (a candidate with near-duplicate points) gets a little
    # relative jitter; the final choice is re-fitted stably anyway.
    for jitter in _SCREEN_JITTER:
        L, info = torch.linalg.cholesky_ex(G[todo] + jitter * scale * eye)
        ok = info == 0
        sub = torch.nonzero(todo).squeeze(-1)
        if bool(ok.any()):
            w[sub[ok]] = torch.cholesky_solve(b[todo][ok], L[ok])
        todo[sub[ok]] = False
        if not bool(todo.any()):
            break
    return w, todo


def _stable_refit(
    model: DisturbanceGP, cand: Tensor, scores: Tensor, top_k: int, sel: _SplitData
) -> tuple[Tensor, float, list[dict[str, Any]]]:
    """The ``top_k`` best screened candidates re-fitted with the stable SR factorisation
    (:func:`sr_score`): the best one's sorted indices, its score and the re-fit records."""
    order = torch.argsort(scores, descending=True)[: max(1, int(top_k))]
    best_idx, best_score, refit = None, -np.inf, []
    for c in order.tolist():
        ids = cand[c].sort().values
        stable = sr_score(model, model.train_z[ids], *sel)
        refit.append({"candidate": c, "screened": float(scores[c]), "stable": stable})
        if stable > best_score:
            best_idx, best_score = ids, stable
    assert best_idx is not None
    return best_idx, best_score, refit


# ---------------------------------------------------------------------- greedy
#: Up to this N the greedy selection forms K_XX once (8 N^2 bytes: 100 MB at N = 3600).
_DENSE_GREEDY_MAX_N = 8000


def _pivoted_cholesky(model: DisturbanceGP, M: int) -> np.ndarray:
    r"""Greedy max-residual-variance pivots of :math:`K_{XX}` (partial pivoted Cholesky).

    Keeps the partial factor :math:`L` (M x N) with :math:`Q = L^\top L` the Nystrom
    approximation on the pivots chosen so far and :math:`d = \mathrm{diag}(K - Q)`.
    """
    x = model.train_z
    n = x.shape[0]
    # One N x N kernel call beats M small ones (K is symmetric: row i is column i): each
    # small call is a few tiny parallel elementwise ops whose thread synchronisation
    # dominates on a busy machine.
    K = model.kernel_matrix(x) if n <= _DENSE_GREEDY_MAX_N else None
    d = model.covar_module(x, diag=True).to_dense().clone()
    d0 = float(d.max())
    L = torch.zeros(M, n, dtype=DTYPE, device=x.device)
    chosen = torch.zeros(n, dtype=torch.bool, device=x.device)
    piv: list[int] = []
    for m in range(M):
        i = int(torch.argmax(torch.where(chosen, -torch.inf, d)))
        piv.append(i)
        chosen[i] = True
        # Once the residual is at rounding level the remaining picks carry no information;
        # still take distinct points, but stop updating the factor (sqrt of rounding noise).
        if float(d[i]) > 1e-13 * d0:
            col = K[i] if K is not None else model.kernel_matrix(x, x[i : i + 1]).squeeze(-1)
            row = (col - L[:m].mT @ L[:m, i]) / float(d[i]) ** 0.5
            L[m] = row
            d = d - row * row
    return np.asarray(piv, dtype=np.int64)


# ---------------------------------------------------------------------- kmeans
def _kmeans_snap(model: DisturbanceGP, M: int, seed: int, iters: int) -> np.ndarray:
    u = model.train_z / model.rbf.lengthscale.detach().reshape(1, -1)
    n = u.shape[0]
    g = torch.Generator().manual_seed(int(seed))
    # k-means++ seeding: spreads the initial centres, so Lloyd rarely empties a cluster.
    first = int(torch.randint(n, (1,), generator=g))
    centres = [u[first]]
    d2 = (u - u[first]).pow(2).sum(-1)
    for _ in range(1, M):
        p = d2.clamp_min(0.0)
        j = int(torch.multinomial(p / p.sum(), 1, generator=g)) if float(p.sum()) > 0 else 0
        centres.append(u[j])
        d2 = torch.minimum(d2, (u - u[j]).pow(2).sum(-1))
    C = torch.stack(centres)
    assign = None
    for _ in range(iters):
        dist = torch.cdist(u, C)
        new = dist.argmin(1)
        if assign is not None and bool((new == assign).all()):
            break
        assign = new
        counts = torch.bincount(assign, minlength=M).to(DTYPE)
        sums = torch.zeros_like(C).index_add_(0, assign, u)
        empty = counts == 0
        C = torch.where(empty[:, None], C, sums / counts.clamp_min(1.0)[:, None])
        if bool(empty.any()):
            # An empty cluster restarts at the points worst served by the current centres.
            far = dist.min(1).values.argsort(descending=True)[: int(empty.sum())]
            C[empty] = u[far]
    # Snap to distinct training points, closest centre-point pairs first, so no centre
    # steals the natural representative of another.
    dist = torch.cdist(C, u)
    order = dist.min(1).values.argsort()
    used = torch.zeros(n, dtype=torch.bool, device=u.device)
    out = np.empty(M, dtype=np.int64)
    for c in order.tolist():
        j = int(torch.where(used, torch.inf, dist[c]).argmin())
        used[j] = True
        out[c] = j
    return out
