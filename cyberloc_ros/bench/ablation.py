"""The paper's tables on the synthetic benchmark, from the same stage functions the nodes run.

Tables 2-3 (Ref_i / 2D-3D merge / greedy / consensus), Tables 4-5 (Baseline = consensus, PGO,
PGO_2D2D, PGO_2D3D, PGBA), the polish table, skip edges, and the covariance consistency of PGBA.
Recall counts every ground-truth frame the run was given (``--every``) and a frame without a
pose is a miss. The localizer never sees the query's ground truth; it is read afterwards to score.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from cyberloc_ros.evaluation import THRESHOLDS_M, Recall, evaluate_poses, format_recall_table

__all__ = ["ablation_tables", "run_ablation"]


def _at_least(a: Recall, b: Recall) -> bool:
    return all(a.recall[t] >= b.recall[t] - 1e-12 for t in a.recall)


def _coverage(poses: dict[int, np.ndarray], covs: dict[int, np.ndarray], gt: dict[int, np.ndarray]) -> float | None:
    """Fraction of (frame, axis) where the true translation error lies within the reported 1 sigma."""
    hits, n = 0, 0
    for k, t in gt.items():
        if k in poses and k in covs:
            sigma = np.sqrt(np.maximum(np.diag(covs[k])[:3], 0.0))
            err = np.abs(poses[k][:3, 3] - t[:3, 3])
            hits += int((err <= sigma).sum())
            n += 3
    return hits / n if n else None


def ablation_tables(res: Any, gt_all: dict[int, np.ndarray], *, skip: bool = True) -> dict[str, Any]:
    """Every table of the ablation from one batch result (see the module docstring)."""
    from cyberloc_ros.consensus import skip_benefit

    given = set(res.stamps)
    gt = {k: v for k, v in gt_all.items() if k in given}
    refs = {f"Ref_{i}": evaluate_poses(f"Ref_{i}", res.poses_of(m), gt) for i, m in enumerate(res.map_ids)}
    base = {n: evaluate_poses(n, res.poses_of(n), gt) for n in ("merged", "greedy", "consensus")
            if n != "merged" or res.merged}
    refine = {n: evaluate_poses(n, res.poses_of(n), gt) for n in ("PGO", "PGO_2D2D", "PGO_2D3D", "PGBA")
              if n in res.refined}
    out: dict[str, Any] = {"ground_truth_frames": len(gt_all), "evaluated_frames": len(gt),
                           "reference_sessions": {f"Ref_{i}": m for i, m in enumerate(res.map_ids)},
                           "consensus_table": {k: v.to_dict() for k, v in {**refs, **base}.items()},
                           "refinement_table": {"Baseline": base["consensus"].to_dict(),
                                                **{k: v.to_dict() for k, v in refine.items()}}}
    best = max(refs.values(), key=lambda r: sum(r.recall.values()))
    out["checks"] = {"consensus_at_least_best_single_map": all(base["consensus"].recall[t] >= max(
        r.recall[t] for r in refs.values()) - 1e-12 for t in THRESHOLDS_M)}
    if "PGBA" in refine and "PGO" in refine:
        out["checks"]["PGBA_at_least_PGO"] = _at_least(refine["PGBA"], refine["PGO"])
        out["checks"]["PGO_at_least_consensus"] = _at_least(refine["PGO"], base["consensus"])
    text = [format_recall_table([*refs.values(), *base.values()], "Localization and consensus (paper Tables 2-3)"),
            format_recall_table([Recall(**{**base["consensus"].__dict__, "name": "Baseline"}), *refine.values()],
                                "Refinement (paper Tables 4-5)")]
    if "polished" in res.refined:
        pol = evaluate_poses("Polish", res.poses_of("polished"), gt)
        out["polish_table"] = {"Baseline": refine["PGBA"].to_dict(), "Polish": pol.to_dict()}
        text.append(format_recall_table([Recall(**{**refine["PGBA"].__dict__, "name": "Baseline (PGBA)"}), pol],
                                        "Pose polishing (paper Table 6)"))
    if "PGBA" in res.refined_covariances:
        out["pgba_1sigma_coverage"] = _coverage(res.refined["PGBA"], res.refined_covariances["PGBA"], gt)
        text.append(f"PGBA covariance: the 1-sigma translation bound contains the true error on "
                    f"{100 * (out['pgba_1sigma_coverage'] or 0):.1f}% of (frame, axis) pairs (Gaussian: 68.3%)")
    if skip and res.skip_tracks:
        gt_list = [gt.get(f.stamp_ns) for f in res.frames]
        sb = skip_benefit(res.frames, [*res.tracks, *res.skip_tracks], res.camera, gt_list, max_skips=(1, 2))
        out["skip_edges"] = {str(k): v for k, v in sb.items()}
        rows = ["| max skip | " + " | ".join(f"{t:g} m" for t in THRESHOLDS_M) + " | frames changed |",
                "|---|" + "---|" * (len(THRESHOLDS_M) + 1)]
        for k, v in sorted(sb.items()):
            rows.append(f"| {k} | " + " | ".join(f"{100 * v[f'recall@{t:g}m']:.1f}%" for t in THRESHOLDS_M)
                        + f" | {int(v['changed_frames'])} |")
        text.append("### Consensus with skip edges (k -> k+2)\n\n" + "\n".join(rows))
    out["best_single_map"] = best.name
    out["markdown"] = "\n\n".join(text)
    return out


def _coverage_by_method(res: Any, gt_all: dict[int, np.ndarray]) -> dict[str, float | None]:
    """PGBA's 1-sigma coverage with each covariance method (refinement.COVARIANCE_METHODS), same poses.

    The configured method's figure is the batch result's own; only the others are refined again.
    """
    from dataclasses import replace

    from cyberloc_ros.pipeline import BatchConfig, refine_inputs
    from cyberloc_ros.refinement import COVARIANCE_METHODS, refine_batch

    given = set(res.stamps)
    gt = {k: v for k, v in gt_all.items() if k in given}
    base = replace(BatchConfig().refinement, variant="PGBA")
    out: dict[str, float | None] = {base.covariance: _coverage(res.refined.get("PGBA", {}),
                                                               res.refined_covariances.get("PGBA", {}), gt)}
    frames = refine_inputs(res, res.consensus)
    for method in (m for m in COVARIANCE_METHODS if m != base.covariance):
        r = refine_batch(frames, replace(base, covariance=method))
        poses = {int(s): r.world_from_cam0[i] for i, s in enumerate(r.stamps_ns) if r.valid[i]}
        covs = {int(s): r.covariances_ros[i] for i, s in enumerate(r.stamps_ns) if r.valid[i]}
        out[method] = _coverage(poses, covs, gt)
    return dict(sorted(out.items()))


def run_ablation(out_json: Path, *, data_dir: Path, preset: str = "demo", every: int = 2,
                 progress: bool = False) -> dict[str, Any]:
    """Prepare (or reuse) the synthetic benchmark, run the batch pipeline with polishing, print and save."""
    from cyberloc_ros.bench.data import prepare_synthetic
    from cyberloc_ros.pipeline import BatchConfig, run_batch
    from cyberloc_ros.session import load_session

    data = prepare_synthetic(data_dir, preset, progress=progress)
    bag = data.bags[data.query]
    res = run_batch(data.maps, bag, BatchConfig(every=every, skip_matches=True, polish=True, progress=progress))
    gt_all = load_session(bag, images=False, anchor=res.anchor).map_from_cam0_gt
    out = ablation_tables(res, gt_all)
    out["pgba_1sigma_coverage_by_method"] = _coverage_by_method(res, gt_all)
    out["markdown"] += "\n\nPGBA 1-sigma coverage by covariance method: " + ", ".join(
        f"{m} {'-' if v is None else f'{100 * v:.1f}%'}" for m, v in out["pgba_1sigma_coverage_by_method"].items())
    out.update({"preset": preset, "every": every, "query": data.query, "timings_s": res.timings_s})
    print(out["markdown"])
    print("\nchecks:", json.dumps(out["checks"]))
    from cyberloc_ros.bench.provenance import write_result

    # numpy scalars as numbers (provenance's writer would turn what json cannot encode into strings)
    plain = json.loads(json.dumps(out, default=float))
    write_result(out_json, plain, title=f"Localization, consensus and refinement tables: {preset} scene, every {every}",
                 markdown=out["markdown"])
    print(f"\nwrote {out_json}")
    return out
