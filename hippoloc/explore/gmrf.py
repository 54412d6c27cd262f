"""GMRF beliefs of a field over a lattice (thesis eqs. 4.31-4.43).

The lattice covers the domain [0, Lx] x [0, Ly] with nx x ny vertices and ``border`` extra
rings of vertices around it (so that the domain's edges are not the field's edges). The prior
is CAR(1) (eq. 4.32): Q = kappa (alpha I + L), L the lattice's graph Laplacian, so an inner
vertex has (4 + alpha) kappa on the diagonal and -kappa to each of its four neighbours, and a
vertex on the outer ring fewer neighbours (a Neumann border). A measurement at a point s sees
A(s) w, the bilinear shape functions (eq. 4.43) of the cell that holds s (eq. 4.42): four
non-zeros per row. In three axes (depth layers, issue 22) the same with six neighbours and the
trilinear shape functions of a cell's eight vertices.

Posterior (eqs. 4.35-4.38): precision Q + A^T A / sigma^2. The belief keeps the covariance
Sigma itself and updates it measurement by measurement (the rank-one form of eq. 4.37:
Sigma <- Sigma - s s^T / (sigma^2 + a^T s), s = Sigma a, with a the measurement's 4-sparse
row), so the predictive variance of any point or path (eq. 4.38) is a 4 x 4 gather: a^T
Sigma_cell a, exactly, for all rollout points in one vectorised call. That is O(n^2) memory
and O(n^2) per measurement: right for the few hundred to few thousand vertices of a tank
(the thesis: 144); SparseGMRFBelief below is the same belief for 10,000 vertices and more.

Forgetting (eq. 4.33): w_t+1 = phi (w_t - mu0) + mu0 + sqrt(1 - phi^2) e, e ~ the prior,
so mean -> mu0 + phi (mean - mu0), Sigma -> phi^2 Sigma + (1 - phi^2) Sigma_prior.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class Lattice:
    """A regular lattice over [0, Lx] x [0, Ly] (two axes) or [0, Lx] x [0, Ly] x [0, Lz]
    (three: z positive down from the water's surface, DESIGN.md's tank frame, in depth layers).
    ``border`` rings of extra vertices go around the horizontal axes only: the surface and the
    bottom are the field's real edges (a Neumann border there is the physics), the domain's
    sides are not. Vertices are numbered x fastest, then y, then z."""

    size_m: tuple = (10.0, 10.0)
    shape: tuple = (12, 12)          # vertices inside the domain, x then y (then z) (thesis: 144)
    border: int = 1                  # extra rings of vertices around the domain (x and y)

    def __post_init__(self):
        if len(self.size_m) not in (2, 3) or len(self.shape) != len(self.size_m):
            raise ValueError("a lattice has two or three axes, a size and a vertex count for each")
        if any(s <= 0 for s in self.size_m):
            raise ValueError("lattice size must be > 0")
        if any(n < 2 for n in self.shape) or self.border < 0:
            raise ValueError("a lattice needs at least 2 vertices along each axis inside and border >= 0")

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def borders(self) -> np.ndarray:
        return np.array([self.border, self.border, 0][: self.ndim])

    @property
    def spacing(self) -> np.ndarray:
        return np.asarray(self.size_m, float) / (np.asarray(self.shape) - 1)

    @property
    def dims(self) -> tuple:
        """Vertices per axis, border included."""
        return tuple(int(n) for n in np.asarray(self.shape) + 2 * self.borders)

    @property
    def n(self) -> int:
        return int(np.prod(self.dims))

    @property
    def origin(self) -> np.ndarray:
        return -self.borders * self.spacing

    def kernel_geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(origin, spacing, dims) as three-axis arrays for the compiled rollouts
        (rollouts.py): a plane is one layer (dims z = 1)."""
        pad = 3 - self.ndim
        return (np.r_[self.origin, np.zeros(pad)], np.r_[self.spacing, np.ones(pad)],
                np.r_[np.asarray(self.dims), np.ones(pad, int)].astype(np.int64))

    def index(self, i, j, k=0):
        """Vertex number of lattice indices (i along x, j along y, k along z), border included."""
        nx, ny = self.dims[:2]
        return (np.asarray(k) * ny + np.asarray(j)) * nx + np.asarray(i)

    def _grid(self, ranges) -> np.ndarray:
        """Index tuples (m, ndim) of the product of ``ranges`` per axis, x fastest."""
        mesh = np.meshgrid(*ranges[::-1], indexing="ij")
        return np.column_stack([m.ravel() for m in mesh[::-1]])

    def vertices(self) -> np.ndarray:
        return self.origin + self._grid([np.arange(d) for d in self.dims]) * self.spacing

    def inner(self) -> np.ndarray:
        """Vertex numbers of the vertices inside the domain (the reference points of the
        total predictive variance, thesis Fig. 4.7)."""
        ijk = self._grid([np.arange(b, b + s) for b, s in zip(self.borders, self.shape)])
        return self.index(*ijk.T)

    def precision(self, kappa: float = 1.0, alpha: float = 0.001) -> sp.csr_matrix:
        """CAR(1) precision kappa (alpha I + L) with Neumann border (eq. 4.32); in three
        axes a vertex has up to six neighbours."""
        idx = np.arange(self.n).reshape(self.dims[::-1])             # (nz,) ny, nx
        rows, cols = [], []
        for axis in range(self.ndim):
            a = idx.ndim - 1 - axis
            lo = [slice(None)] * idx.ndim
            hi = [slice(None)] * idx.ndim
            lo[a], hi[a] = slice(None, -1), slice(1, None)
            rows.append(idx[tuple(lo)].ravel())
            cols.append(idx[tuple(hi)].ravel())
        r, c = np.concatenate(rows), np.concatenate(cols)
        W = sp.coo_matrix((np.ones(r.size), (r, c)), shape=(self.n, self.n))
        W = (W + W.T).tocsr()
        deg = np.asarray(W.sum(axis=1)).ravel()
        return (kappa * (sp.diags(deg + alpha) - W)).tocsr()

    @property
    def corners(self) -> int:
        return 2 ** self.ndim

    def cells(self, points) -> tuple[np.ndarray, np.ndarray]:
        """For points (..., ndim): the vertex numbers of each one's cell (..., 2^ndim) and the
        bilinear (eq. 4.43) or trilinear weights, in the order (i, j), (i+1, j), (i+1, j+1),
        (i, j+1), in three axes those four at layer k and then at k+1. Points outside the
        lattice are clamped onto it."""
        p = (np.asarray(points, float) - self.origin) / self.spacing
        nx, ny = self.dims[:2]
        i = np.clip(np.floor(p[..., 0]).astype(int), 0, nx - 2)
        j = np.clip(np.floor(p[..., 1]).astype(int), 0, ny - 2)
        fx = np.clip(p[..., 0] - i, 0.0, 1.0)
        fy = np.clip(p[..., 1] - j, 0.0, 1.0)
        corners = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)]
        w = [(1 - fx) * (1 - fy), fx * (1 - fy), fx * fy, (1 - fx) * fy]
        if self.ndim == 2:
            idx = np.stack([self.index(a, b) for a, b in corners], -1)
            return idx, np.stack(w, -1)
        k = np.clip(np.floor(p[..., 2]).astype(int), 0, self.dims[2] - 2)
        fz = np.clip(p[..., 2] - k, 0.0, 1.0)
        idx = np.stack([self.index(a, b, k) for a, b in corners] + [self.index(a, b, k + 1) for a, b in corners], -1)
        return idx, np.stack([x * (1 - fz) for x in w] + [x * fz for x in w], -1)

    def cell_corners(self) -> np.ndarray:
        """The vertex numbers (cells, 2^ndim) of every cell, in the order of ``cells``; a
        cell is numbered by its first corner's indices, x fastest."""
        first = self._grid([np.arange(d - 1) for d in self.dims])
        return self.cells(self.origin + (first + 0.5) * self.spacing)[0]

    def cell_number(self, first_corner) -> np.ndarray:
        """The cell number (as in ``cell_corners``) of cells given by their first vertex."""
        d = np.asarray(self.dims)
        v = np.asarray(first_corner)
        i, j, k = v % d[0], (v // d[0]) % d[1], v // (d[0] * d[1])
        return (k * (d[1] - 1) + j) * (d[0] - 1) + i

    def observation(self, points) -> sp.csr_matrix:
        """The sparse observation matrix A (m, n) of points (m, ndim) (eq. 4.42)."""
        idx, w = self.cells(np.atleast_2d(points))
        m, c = idx.shape
        return sp.csr_matrix((w.ravel(), (np.repeat(np.arange(m), c), idx.ravel())), shape=(m, self.n))


def prior_covariance(Q) -> np.ndarray:
    """Q^-1 with the BLAS on one thread: a threaded LAPACK inverse differs in the last bits
    with the thread count, Dask's workers run one thread, and a campaign must give the same
    numbers on Dask as serially (the path-integral sampling amplifies any difference)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return np.linalg.inv(Q.toarray())


class GMRFBelief:
    """A GMRF belief of one scalar field (a concentration, or one flow component)."""

    def __init__(self, lattice: Lattice, noise_var: float, kappa: float = 1.0, alpha: float = 0.001,
                 prior_mean: float = 0.0):
        if noise_var <= 0:
            raise ValueError("the measurement variance must be > 0")
        self.lattice = lattice
        self.noise_var = float(noise_var)
        self.prior_mean = float(prior_mean)
        self.Q = lattice.precision(kappa, alpha)
        self.prior_cov = prior_covariance(self.Q)
        self.cov = self.prior_cov.copy()
        self.mean = np.full(lattice.n, self.prior_mean)
        self.measurements = 0

    def _downdate(self, cov: np.ndarray, idx, w) -> tuple[np.ndarray, float]:
        """One measurement with shape function (idx, w) conditioned into ``cov`` in place
        (eq. 4.37); returns Sigma a and the innovation variance sigma^2 + a^T Sigma a.
        Element-wise sums, not BLAS: a threaded BLAS sums in an order that depends on the
        machine's threads, and a campaign's runs must give the same numbers anywhere."""
        s = (cov[:, idx] * w).sum(axis=1)                        # Sigma a
        d = self.noise_var + float((w * s[idx]).sum())
        cov -= np.multiply.outer(s, s / d)
        return s, d

    def update(self, points, z) -> None:
        """Fuse measurements z (m,) taken at points (m, 2), one at a time (eq. 4.36-4.37)."""
        idx, w = self.lattice.cells(np.atleast_2d(points))
        for k, zk in enumerate(np.atleast_1d(np.asarray(z, float))):
            prediction = float((w[k] * self.mean[idx[k]]).sum())
            s, d = self._downdate(self.cov, idx[k], w[k])
            self.mean += s * ((zk - prediction) / d)
            self.measurements += 1

    def covariance_after(self, points) -> np.ndarray:
        """The covariance this belief would have after measurements at ``points`` (m, 2),
        whatever their values (a Gaussian's covariance does not depend on them): what a
        planner expects once the other vehicles have flown their intended paths. The belief
        itself is left as it is."""
        cov = self.cov.copy()
        if len(points) == 0:
            return cov
        idx, w = self.lattice.cells(np.atleast_2d(points))
        for k in range(len(idx)):
            self._downdate(cov, idx[k], w[k])
        return cov

    def forget(self, phi: float) -> None:
        """AR(1) forgetting for a time-varying field (eq. 4.33), one step of factor phi."""
        if not 0.0 <= phi <= 1.0:
            raise ValueError("phi must be in [0, 1]")
        self.mean = self.prior_mean + phi * (self.mean - self.prior_mean)
        self.cov = phi * phi * self.cov + (1 - phi * phi) * self.prior_cov

    def mean_at(self, points) -> np.ndarray:
        idx, w = self.lattice.cells(points)
        return np.sum(self.mean[idx] * w, axis=-1)

    def variance_at(self, points) -> np.ndarray:
        """Predictive variance a(s)^T Sigma a(s) at points (..., 2) (eq. 4.38), vectorised."""
        idx, w = self.lattice.cells(points)
        block = self.cov[idx[..., :, None], idx[..., None, :]]      # (..., 4, 4)
        return np.einsum("...i,...ij,...j->...", w, block, w)

    def vertex_variance(self) -> np.ndarray:
        return np.diag(self.cov).copy()

    def total_variance(self) -> float:
        """Sum of the predictive variance at the vertices inside the domain (thesis Fig. 4.7)."""
        return float(np.diag(self.cov)[self.lattice.inner()].sum())


class SparseGMRFBelief:
    """The same belief for large lattices (10,000 vertices and more) without a dense
    covariance: the posterior precision Q + A^T A / sigma^2 stays sparse and is factorised
    (SuperLU, scipy) once per batch of measurements; each measurement's Sigma a comes from one
    sparse solve (the batch's earlier measurements applied by Sherman-Morrison), and only what
    the controller reads is kept up to date by rank-one downdates: the vertex variances and,
    per lattice cell, the 4 x 4 (in depth layers 8 x 8) covariance block of its vertices, so the variance at any point
    (eq. 4.38) stays exact. The prior's blocks come from sparse solves against unit vectors in
    batches (a few seconds for 10,000 vertices, once). No AR(1) forgetting here, and no
    variance-reduction cost (it needs whole columns of Sigma): the PI cost is minus the
    variance, eq. 4.7's form. ``bench/bench_explore.py`` measures it."""

    def __init__(self, lattice: Lattice, noise_var: float, kappa: float = 1.0, alpha: float = 0.001,
                 prior_mean: float = 0.0, batch: int = 256):
        import scipy.sparse.linalg as spl

        if noise_var <= 0:
            raise ValueError("the measurement variance must be > 0")
        self.lattice = lattice
        self.noise_var = float(noise_var)
        self.prior_mean = float(prior_mean)
        self.Q = lattice.precision(kappa, alpha).tocsc()
        self.precision = self.Q.copy()
        self.mean = np.full(lattice.n, self.prior_mean)
        self.cell_vertices = lattice.cell_corners()                        # (cells, 2^ndim)
        c = lattice.corners
        self.blocks = np.empty((len(self.cell_vertices), c, c))
        self.diag = np.empty(lattice.n)
        lu = spl.splu(self.Q)
        # which cells (and which corner) each vertex belongs to, to fill the blocks column-wise
        owner_cells = [[] for _ in range(lattice.n)]
        for c, verts in enumerate(self.cell_vertices):
            for r, v in enumerate(verts):
                owner_cells[v].append((c, r))
        for start in range(0, lattice.n, batch):
            cols = np.arange(start, min(start + batch, lattice.n))
            E = np.zeros((lattice.n, cols.size))
            E[cols, np.arange(cols.size)] = 1.0
            X = lu.solve(E)                                          # Sigma[:, cols]
            self.diag[cols] = X[cols, np.arange(cols.size)]
            for k, v in enumerate(cols):
                for c, r in owner_cells[v]:
                    self.blocks[c, :, r] = X[self.cell_vertices[c], k]
        self.measurements = 0

    def cells(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Cell numbers (...,) and the bilinear or trilinear weights (..., 2^ndim) of points."""
        idx, w = self.lattice.cells(points)
        return self.lattice.cell_number(idx[..., 0]), w

    def update(self, points, z) -> None:
        import scipy.sparse.linalg as spl

        pts = np.atleast_2d(points)
        z = np.atleast_1d(np.asarray(z, float))
        idx, w = self.lattice.cells(pts)
        lu = spl.splu(self.precision.tocsc())
        done = []                                        # (s, d) of this batch's earlier ones
        for k in range(len(z)):
            a = np.zeros(self.lattice.n)
            a[idx[k]] = w[k]
            s = lu.solve(a)
            for s_l, d_l in done:
                s = s - s_l * ((s_l @ a) / d_l)
            d = self.noise_var + float((w[k] * s[idx[k]]).sum())
            self.mean += s * ((z[k] - float((w[k] * self.mean[idx[k]]).sum())) / d)
            self.diag -= s * s / d
            sc = s[self.cell_vertices]                                   # (cells, 4)
            self.blocks -= sc[:, :, None] * sc[:, None, :] / d
            done.append((s, d))
            self.measurements += 1
        A = self.lattice.observation(pts)
        self.precision = (self.precision + (A.T @ A) / self.noise_var).tocsc()

    def forget(self, phi: float) -> None:
        raise NotImplementedError("AR(1) forgetting needs the dense belief (GMRFBelief)")

    def mean_at(self, points) -> np.ndarray:
        idx, w = self.lattice.cells(points)
        return np.sum(self.mean[idx] * w, axis=-1)

    def variance_at(self, points) -> np.ndarray:
        c, w = self.cells(points)
        return np.einsum("...i,...ij,...j->...", w, self.blocks[c], w)

    def vertex_variance(self) -> np.ndarray:
        return self.diag.copy()

    def total_variance(self) -> float:
        return float(self.diag[self.lattice.inner()].sum())
