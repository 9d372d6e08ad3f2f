"""The Markdown tables of an evaluation report (`evaluate.report`): the metrics table, the
comparison with the learning-free references, and the pose table of `--pose`.

Host side, over the report's JSON-able dict; nothing here computes a metric. The names
stay importable from `acoid_jax.evaluate` for existing callers.
"""

from __future__ import annotations

from collections.abc import Mapping

from acoid_jax import diagnostics


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.4f}"


def table(doc: Mapping) -> str:
    """The Markdown metrics table of a report: one row per policy."""
    head = (
        f"CoID on {doc['split']}: {doc['pairs']} pairs, budgets {doc['budgets']} "
        f"({doc['rounds']} rounds), {doc['matcher']} matcher, tau = {doc['tau']:.3f} "
        f"({_tau_note(doc)})\n"
        "precision/recall/F1/BIS: collaborator -> ego (the paper's query direction); "
        "'both' pools the two directions.\n\n"
    )
    cols = (
        "policy",
        "precision",
        "recall",
        "F1",
        "BIS",
        "F1 both",
        "BIS both",
        "BIS ego->col",
        "covis P",
        "covis R",
        "nodes/pair",
        "bytes/pair",
    )
    lines = ["| " + " | ".join(cols) + " |", "|---" + "|---:" * (len(cols) - 1) + "|"]
    for pol, e in doc["policies"].items():
        c2e, both, e2c = e["col_to_ego"], e["both"], e["ego_to_col"]
        vals = [c2e["precision"], c2e["recall"], c2e["f1"], c2e["bis"], both["f1"], both["bis"]]
        vals += [e2c["bis"], both["covis_precision"], both["covis_recall"]]
        row = [pol, *map(_fmt, vals), f"{both['sent_per_pair']:.1f}", f"{e['bytes_per_pair']:.0f}"]
        lines.append("| " + " | ".join(row) + " |")
    return head + "\n".join(lines)


def _tau_note(doc: Mapping) -> str:
    src = doc["tau_source"]
    if src in ("val", "train"):
        return f"best F1 {doc['tau_f1']:.3f} on {src}, policy {doc['tau_policy']}"
    return {"config": "given", "default": "default, no validation data"}.get(src, src)


COMPARED = (("node_acc", "node accuracy"), ("retrieval_auc", "retrieval AUC"), ("f1", "F1"))


def _compared_values(entry: Mapping, policy: str) -> dict[str, float | None]:
    c2e = entry["policies"][policy]["col_to_ego"]
    return entry["diagnostics"] | {"f1": c2e["f1"], "bis": c2e["bis"], "tau": entry["tau"]}


def comparison_table(doc: Mapping) -> str:
    """The trained model beside the learning-free references (Markdown), and a verdict
    line naming every reference it does not beat on node accuracy, AUC or F1."""
    pol = doc["tau_policy"]
    rows = {"trained model": _compared_values(doc, pol)}
    for kind, entry in doc["references"].items():
        rows[diagnostics.REFERENCE_TITLES[kind]] = _compared_values(entry, pol)
    head = (
        f"Trained model vs learning-free references on {doc['split']} (policy {pol}, "
        f"budgets {doc['budgets']}; F1/BIS collaborator -> ego; each with its own tau):\n\n"
    )
    lines = [
        "| embeddings | node accuracy | retrieval AUC | F1 | BIS | tau |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, v in rows.items():
        vals = [v["node_acc"], v["retrieval_auc"], v["f1"], v["bis"], v["tau"]]
        lines.append(f"| {name} | " + " | ".join(map(_fmt, vals)) + " |")
    model_v, losses_to = rows["trained model"], []
    for name, v in list(rows.items())[1:]:
        worse = [
            label
            for key, label in COMPARED
            if model_v[key] is None or (v[key] is not None and model_v[key] <= v[key])
        ]
        if worse:
            losses_to.append(f"{name} ({', '.join(worse)})")
    verdict = (
        "verdict: the trained model beats every learning-free reference on node accuracy, "
        "retrieval AUC and F1."
        if not losses_to
        else "verdict: the trained model does NOT beat " + "; ".join(losses_to) + "."
    )
    return head + "\n".join(lines) + "\n\n" + verdict


def pose_table(doc: Mapping) -> str:
    """The pose and fusion metrics of `--pose` (`doc["pose"]`, from
    `eval_report.report_pose`), one row per policy (Markdown)."""
    first = next(iter(doc["pose"].values()))
    head = (
        f"Relative pose from the collaborator -> ego matches on {doc['split']} (budgets "
        f"{doc['budgets']}, tau = {doc['tau']:.3f})\nsuccess = translation error < "
        f"{first['t_thresh_m']:g} m and yaw error < {first['yaw_thresh_deg']:g} deg; medians "
        "over the pairs with an estimate; fusion per pair.\n\n"
    )
    cols = (
        "policy",
        "pose success",
        "no estimate",
        "median t err (m)",
        "median yaw err (deg)",
        "matches/pair",
        "duplicates/pair",
        "gained/pair",
        "merged err (m)",
    )
    lines = ["| " + " | ".join(cols) + " |", "|---" + "|---:" * (len(cols) - 1) + "|"]
    for pol, e in doc["pose"].items():
        n, f = e["pairs"], e["fusion"]
        vals = [e["success_rate"], e["no_estimate_rate"], e["median_t_err_m"]]
        vals += [e["median_yaw_err_deg"], e["correspondences_per_pair"]]
        vals += [f["duplicates"] / n, f["gained"] / n, f["merged_err_m"]]
        lines.append("| " + " | ".join([pol, *map(_fmt, vals)]) + " |")
    return head + "\n".join(lines)
