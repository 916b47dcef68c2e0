"""Completion of partial scenes (thesis Sec. 5.2, Fig. 5.6) from draws of the exact scene sampler: the missing
objects predicted by the unused parts of the covers' types, per draw and averaged over the kept draws.

Kept apart from ``zoo.scene`` so that the ``run_chains`` worker processes evaluating ``draw_completion`` import
nothing beyond the sampler.
"""

import math

import numpy as np

from spatialzoo.inference import scene as I
from spatialzoo.models import scene as M


def completion(problem: I.Problem, states, first_scene: int) -> list[dict]:
    """Of each of ``states`` (one per chain): for every instance of the scenes from ``first_scene`` on and every
    part of its type it does not use, the probability that the part's object is missing (its activation
    probability 5.13), its label predictive (5.16) and the mean and covariance in scene coordinates of its
    location predictive (5.15 transformed by the instance pose). ``posterior_completion`` averages over draws."""
    cfg = problem.config
    labels = problem.data.labels
    out = []
    for chain, state in enumerate(states):
        for s in range(first_scene, len(problem.data.scenes)):
            ranked = sorted(state.scenes[s].instances, key=lambda i: min([o for _, o in i.parts], default=1 << 30))
            for rank, inst in enumerate(ranked):
                ts = state.types[inst.type]
                used = dict(inst.parts)
                for k, part in ts.parts.items():
                    if k in used:
                        continue
                    df, mu, scale = M.part_predictive(cfg, part.n, part.sx, part.sxx)
                    cov = scale * (df / (df - 2) if df > 2 else math.inf)
                    r = M.rotation(inst.pose[2])
                    probs = (part.counts + cfg.label_beta) / (part.n + len(labels) * cfg.label_beta)
                    out.append({
                        "scene": problem.data.scenes[s].id, "chain": chain, "instance": rank,
                        "type": int(inst.type), "part": int(k),
                        "p_missing": float(part.n / (ts.n_instances - 1 + cfg.c_p)),
                        "label_probabilities": {lab: float(p) for lab, p in zip(labels, probs)},
                        "mean": M.to_scene_frame(mu[None], inst.pose)[0].tolist(),
                        "cov": (r @ cov @ r.T).tolist(),
                    })
    return out


def draw_completion(state: I.State, problem: I.Problem, first_scene: int) -> list[dict]:
    """``completion`` of one kept draw: the ``run_chains`` keep hook of ``zoo.scene.parse(..., complete=True)``."""
    return completion(problem, [state], first_scene)


RADIUS = 0.10  # m: predictions of one label nearer than this to a cluster's mean join the cluster
ABOUT = ("p_missing: the posterior probability, over the kept draws of the chain, that the scene misses an object "
         "at this place (an unused part of a cover's type, activation 5.13), with its label (5.16) and location "
         "(5.15) predictives")


def posterior_completion(res: I.ChainResult) -> list[dict]:
    """Completion averaged over the kept draws of each chain (``res`` of ``zoo.scene.parse(..., complete=True)``).

    Per chain and scene, the draws' ``completion`` entries are clustered greedily in decreasing p_missing: an
    entry joins the nearest cluster of its most likely label whose mean lies within RADIUS, else it starts
    one. One entry per cluster: p_missing, the posterior probability that an object is missing there,
    is the mean over the chain's draws of 1 - prod(1 - p) over the cluster's entries of the draw (p: the
    activation probability 5.13; 0 in draws without one); label_probabilities (5.16), mean and cov (of the
    mixture of the location predictives 5.15) weight the entries by p; draws: the fraction of the draws that
    predict the object."""
    if res.kept is None:
        raise ValueError("completion: the chains kept no completion (run zoo.scene.parse with complete=True)")
    out = []
    for chain, kept in enumerate(res.kept):
        by_scene: dict = {}
        for d, entries in enumerate(kept):
            for e in entries:
                by_scene.setdefault(e["scene"], []).append((d, e))
        for scene, items in by_scene.items():
            clusters: list = []  # [label, weighted mean, total weight, members]
            for d, e in sorted(items, key=lambda item: -item[1]["p_missing"]):
                probs = e["label_probabilities"]
                label, mean, p = max(probs, key=probs.get), np.asarray(e["mean"]), e["p_missing"]
                dist = [np.hypot(*(c[1] - mean)) if c[0] == label else math.inf for c in clusters]
                if not dist or min(dist) > RADIUS:
                    clusters.append([label, mean, 0.0, []])
                    dist.append(0.0)
                c = clusters[int(np.argmin(dist))]
                c[1] = (c[1] * c[2] + mean * p) / (c[2] + p)
                c[2] += p
                c[3].append((d, e))
            entries = [_cluster_entry(chain, scene, c[3], len(kept)) for c in clusters]
            out += sorted(entries, key=lambda e: -e["p_missing"])
    return out


def _cluster_entry(chain: int, scene: str, members: list, n_draws: int) -> dict:
    p = np.array([e["p_missing"] for _, e in members])
    w = p / p.sum()
    means = np.array([e["mean"] for _, e in members])
    mean = w @ means
    dev = means - mean
    cov = np.einsum("e,eij->ij", w, np.array([e["cov"] for _, e in members]) + dev[:, :, None] * dev[:, None, :])
    none_missing = np.ones(n_draws)
    for (d, _), q in zip(members, p):
        none_missing[d] *= 1 - q
    labels = members[0][1]["label_probabilities"]
    return {"scene": scene, "chain": chain, "p_missing": float(np.mean(1 - none_missing)),
            "label_probabilities": {lab: float(sum(wi * e["label_probabilities"][lab] for wi, (_, e) in
                                                   zip(w, members))) for lab in labels},
            "mean": mean.tolist(), "cov": cov.tolist(), "draws": len({d for d, _ in members}) / n_draws}
