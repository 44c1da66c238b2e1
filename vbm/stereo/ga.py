"""The real-coded "1-step" genetic algorithm of RT-3DP: a population of poses φ = (x, y, z, ε3)
that keeps evolving across video frames instead of restarting at each one.

Each generation keeps ``elites`` individuals, fills the rest by tournament selection, BLX-α
(blend) crossover and Gaussian mutation whose per-gene σ adapts by the 1/5 success rule
(Rechenberg), plus a few random immigrants so a lost track can be found again. The 4-DOF pose
group (translation + rotation about z) is closed under composition, so the population can be
re-expressed exactly when the model changes (:func:`compose4`, :func:`invert4`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from vbm.errors import ConfigError

N_GENES = 4  # x, y, z (m), ε3 (rad)


def compose4(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a ∘ b for 4-DOF poses [...,4]: (t_a + Rz(θ_a) t_b, z_a + z_b, θ_a + θ_b)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 3]), np.sin(a[..., 3])
    out = np.empty(np.broadcast(a, b).shape)
    out[..., 0] = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    out[..., 1] = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    out[..., 2] = a[..., 2] + b[..., 2]
    out[..., 3] = a[..., 3] + b[..., 3]
    return out


def invert4(a: np.ndarray) -> np.ndarray:
    """The inverse of a 4-DOF pose [...,4]."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a[..., 3]), np.sin(a[..., 3])
    out = np.empty(a.shape)
    out[..., 0] = -(c * a[..., 0] + s * a[..., 1])
    out[..., 1] = -(-s * a[..., 0] + c * a[..., 1])
    out[..., 2] = -a[..., 2]
    out[..., 3] = -a[..., 3]
    return out


def pose4_matrix(phi: np.ndarray) -> np.ndarray:
    """The homogeneous transform of eq. 4 for φ = (x, y, z, ε3): [[Rz(ε3), (x, y, z)], [0, 1]]."""
    x, y, z, e = (float(v) for v in phi)
    c, s = np.cos(e), np.sin(e)
    return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])


@dataclass
class GAParams:
    """The GA's settings (``configs/rt3dp.yaml``, section ``ga``)."""

    population: int
    generations_per_frame: int
    elites: int
    tournament: int
    blend_alpha: float
    mutation_rate: float
    sigma_init: np.ndarray        # [4]: m, m, m, rad
    sigma_min: np.ndarray
    sigma_max: np.ndarray
    sigma_up: float
    sigma_down: float
    target_success: float
    immigrants: float
    search_half_width: np.ndarray  # [4] box around the current best that genes are kept in

    @classmethod
    def from_config(cls, cfg: dict) -> "GAParams":
        def vec(key: str) -> np.ndarray:
            v = cfg[key]
            arr = np.array([v["x_m"], v["y_m"], v["z_m"], np.radians(v["e3_deg"])], dtype=float)
            if np.any(arr <= 0) or not np.all(np.isfinite(arr)):
                raise ConfigError("expected positive x_m, y_m, z_m, e3_deg", field=f"ga.{key}")
            return arr

        p = cls(int(cfg["population"]), int(cfg["generations_per_frame"]), int(cfg["elites"]),
                int(cfg["tournament"]), float(cfg["blend_alpha"]), float(cfg["mutation_rate"]),
                vec("sigma_init"), vec("sigma_min"), vec("sigma_max"), float(cfg["sigma_up"]),
                float(cfg["sigma_down"]), float(cfg["target_success"]), float(cfg["immigrants"]),
                vec("search_half_width"))
        if p.population < 4:
            raise ConfigError(f"expected at least 4, got {p.population}", field="ga.population")
        if not 0 <= p.elites < p.population:
            raise ConfigError(f"expected 0 <= elites < population, got {p.elites}", field="ga.elites")
        if p.generations_per_frame < 1:
            raise ConfigError("expected at least 1", field="ga.generations_per_frame")
        if p.tournament < 1:
            raise ConfigError("expected at least 1", field="ga.tournament")
        if not 0 <= p.mutation_rate <= 1 or not 0 <= p.immigrants < 1:
            raise ConfigError("expected a fraction in [0, 1]", field="ga.mutation_rate")
        return p


@dataclass
class GeneticSearch:
    """The evolving population: genes [P,4], their fitness on the current frame, adaptive σ."""

    params: GAParams
    rng: np.random.Generator
    genes: np.ndarray = field(init=False)
    fitness: np.ndarray = field(init=False)
    sigma: np.ndarray = field(init=False)
    evaluations: int = 0

    def __post_init__(self) -> None:
        self.reset(np.zeros(N_GENES))

    def reset(self, centre: np.ndarray) -> None:
        """A fresh population: Gaussian around ``centre`` with σ_init (the first gene is ``centre`` itself)."""
        p = self.params
        self.sigma = p.sigma_init.copy()
        self.genes = centre + self.rng.standard_normal((p.population, N_GENES)) * p.sigma_init
        self.genes[0] = centre
        self.fitness = np.full(p.population, -np.inf)

    @property
    def best(self) -> np.ndarray:
        return self.genes[int(np.argmax(self.fitness))].copy()

    @property
    def best_fitness(self) -> float:
        return float(np.max(self.fitness))

    def transform(self, fn: Callable[[np.ndarray], np.ndarray]) -> None:
        """Re-express every gene (e.g. on a model update or a motion prediction); fitness becomes stale."""
        self.genes = fn(self.genes)
        self.fitness[:] = -np.inf

    def _children(self, n: int, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p, rng = self.params, self.rng
        P = len(self.genes)
        # tournament selection: the fittest of k random individuals, for both parents
        cand = rng.integers(0, P, size=(n, 2, p.tournament))
        win = np.take_along_axis(cand, np.argmax(self.fitness[cand], axis=2)[..., None], axis=2)[..., 0]
        a, b = self.genes[win[:, 0]], self.genes[win[:, 1]]
        parent_best = np.maximum(self.fitness[win[:, 0]], self.fitness[win[:, 1]])
        # BLX-α: uniform in the parents' box widened by α of its size on each side
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        span = hi - lo
        child = lo - p.blend_alpha * span + rng.random((n, N_GENES)) * (1 + 2 * p.blend_alpha) * span
        # Gaussian mutation with the adaptive per-gene σ
        mutate = rng.random((n, N_GENES)) < p.mutation_rate
        child += mutate * rng.standard_normal((n, N_GENES)) * self.sigma
        # random immigrants, uniform in the search box
        n_imm = int(round(p.immigrants * n))
        if n_imm:
            child[-n_imm:] = centre + (2 * rng.random((n_imm, N_GENES)) - 1) * p.search_half_width
        np.clip(child, centre - p.search_half_width, centre + p.search_half_width, out=child)
        return child, parent_best

    def evolve(self, evaluate: Callable[[np.ndarray], np.ndarray], generations: int | None = None) -> np.ndarray:
        """Run this frame's generations; ``evaluate(genes[K,4]) -> F[K]`` scores a whole batch at once.

        Stale individuals (after a new frame or a transform) are re-scored first. Returns the best gene.
        """
        p = self.params
        stale = ~np.isfinite(self.fitness)
        if stale.any():
            self.fitness[stale] = evaluate(np.ascontiguousarray(self.genes[stale]))
            self.evaluations += int(stale.sum())
        for _ in range(p.generations_per_frame if generations is None else generations):
            centre = self.best
            order = np.argsort(-self.fitness, kind="stable")
            elite_g, elite_f = self.genes[order[:p.elites]], self.fitness[order[:p.elites]]
            n = len(self.genes) - p.elites
            child, parent_best = self._children(n, centre)
            fc = evaluate(np.ascontiguousarray(child))
            self.evaluations += n
            success = float(np.mean(fc > parent_best))
            # 1/5 success rule: widen the search while it pays, narrow it as the population converges
            self.sigma *= p.sigma_up if success > p.target_success else p.sigma_down
            np.clip(self.sigma, p.sigma_min, p.sigma_max, out=self.sigma)
            self.genes = np.concatenate([elite_g, child])
            self.fitness = np.concatenate([elite_f, fc])
        return self.best
