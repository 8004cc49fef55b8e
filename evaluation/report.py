"""An evaluation's report folder: report.json, queries.csv, pr_curve.png and recall_at_n.png."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import platform
from importlib import metadata
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lidarplace.evaluation.protocols import Protocol  # noqa: E402
from lidarplace.files import write_atomic  # noqa: E402

_PACKAGES = ("lidarplace", "numpy", "scipy", "faiss-cpu", "torch", "open3d-cpu", "pydantic", "matplotlib")
QUERY_COLUMNS = ("database", "query", "query_id", "top1_id", "distance", "true_distance", "has_positive", "outcome",
                 "x", "y")


def package_versions() -> dict[str, str | None]:
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def file_sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for chunk in iter(lambda: stream.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def build_manifest(protocol: Protocol, data: dict, descriptors: dict, seeds: dict | None = None) -> dict:
    """What produced a report: every protocol value, the data, where the descriptors came from (encoder
    identity or descriptor file hashes), seeds and package versions."""
    return {"protocol": protocol.model_dump(), "data": data, "descriptors": descriptors,
            "seeds": seeds or {}, "versions": package_versions()}


def _scored_runs(result: dict) -> list[tuple[str, dict]]:
    """(label, single-run result) of a within-sequence result or of each pair of an across-sessions one."""
    if "pairs" in result:
        return [(f"db {pair['database']} / query {pair['query']}", pair) for pair in result["pairs"]]
    return [("", result)]


def _jsonable(value):
    if isinstance(value, dict):
        return {key: _jsonable(item) for key, item in value.items() if key != "queries"}
    if isinstance(value, list | tuple):
        return [_jsonable(item) for item in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _queries_csv(result: dict) -> bytes:
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(QUERY_COLUMNS)
    for _, run in _scored_runs(result):
        queries = run["queries"]
        for row in zip(queries["query_id"], queries["top1_id"], queries["distance"], queries["true_distance"],
                       queries["has_positive"], queries["outcome"], queries["x"], queries["y"], strict=True):
            query_id, top1, distance, true_distance, has_positive, outcome, x, y = row
            writer.writerow([run.get("database", ""), run.get("query", ""), int(query_id), int(top1),
                             f"{distance:.6f}", f"{true_distance:.3f}", int(has_positive), outcome, f"{x:.3f}",
                             f"{y:.3f}"])
    return text.getvalue().encode()


def save_figure(figure, path: Path) -> None:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120, bbox_inches="tight")
    plt.close(figure)
    write_atomic(path, buffer.getvalue())


def plot_pr_curve(result: dict, path: Path) -> None:
    figure, axes = plt.subplots(figsize=(5.5, 4.5))
    for label, run in _scored_runs(result):
        curve = run["pr_curve"]
        scored = np.asarray(curve["f1"]) > 0
        line, = axes.plot(np.asarray(curve["recall"])[scored], np.asarray(curve["precision"])[scored], ".-",
                          markersize=2, linewidth=1, label=f"{label} max-F1 {run['max_f1']:.3f}".strip())
        if run["f1_threshold"] is not None:
            axes.plot(run["f1_recall"], run["f1_precision"], "*", markersize=12, color=line.get_color())
    axes.set(xlabel="recall", ylabel="precision", xlim=(0, 1.02), ylim=(0, 1.05),
             title=f"{result['protocol']}: top-1 precision-recall (* best F1)")
    axes.grid(True, alpha=0.3)
    axes.legend(loc="lower left", fontsize=8)
    save_figure(figure, path)


def plot_recall_at_n(result: dict, path: Path) -> None:
    figure, axes = plt.subplots(figsize=(5.5, 4.5))
    runs = [(label, run) for label, run in _scored_runs(result) if run["recall_at_n"] is not None]
    for label, run in runs:
        recall = 100 * np.asarray(run["recall_at_n"])
        axes.plot(np.arange(1, len(recall) + 1), recall, "o-", markersize=3, label=label or None)
    if len(runs) > 1 and result["recall_at_n"] is not None:
        recall = 100 * np.asarray(result["recall_at_n"])
        axes.plot(np.arange(1, len(recall) + 1), recall, "k--", linewidth=2, label="mean over pairs")
    axes.set(xlabel="N (top-N retrieved)", ylabel="recall@N (%)", ylim=(0, 101),
             title=f"{result['protocol']}: recall@N of queries with a positive")
    axes.grid(True, alpha=0.3)
    if axes.get_legend_handles_labels()[0]:
        axes.legend(loc="lower right", fontsize=8)
    save_figure(figure, path)


def write_report(folder: str | os.PathLike, result: dict, manifest: dict) -> dict[str, Path]:
    """Write the four report files into `folder` (created if needed) and return their paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {name: folder / name for name in ("report.json", "queries.csv", "pr_curve.png", "recall_at_n.png")}
    report = {"metrics": _jsonable(result), "manifest": _jsonable(manifest)}
    write_atomic(paths["report.json"], (json.dumps(report, indent=2) + "\n").encode())
    write_atomic(paths["queries.csv"], _queries_csv(result))
    plot_pr_curve(result, paths["pr_curve.png"])
    plot_recall_at_n(result, paths["recall_at_n.png"])
    return paths


def summary_lines(result: dict) -> list[str]:
    """A few lines for a terminal."""
    def percent(value):
        return "n/a" if value is None else f"{100 * value:.2f}%"

    lines = []
    for label, run in _scored_runs(result):
        line = (f"{label + ': ' if label else ''}{run['num_queries']} queries, {run['num_with_positive']} with a "
                f"positive; recall@1 {percent(run['recall_at_1'])}")
        if run["recall_at_1_percent"] is not None:
            line += f", recall@1% {percent(run['recall_at_1_percent'])} (top {run['one_percent_k']})"
        if run["mrr"] is not None and run["kind"] == "across-sessions":
            line += f", MRR {percent(run['mrr'])}"
        line += f", max-F1 {run['max_f1']:.4f}"
        if run["f1_threshold"] is not None:
            line += (f" (P {run['f1_precision']:.4f}, R {run['f1_recall']:.4f} at distance "
                     f"< {run['f1_threshold']:.3f})")
        lines.append(line)
        lines += [f"warning: {warning['message']}" for warning in run["warnings"]]
    if "pairs" in result:
        lines.append(f"mean over {len(result['pairs']) - len(result['skipped_pairs'])} pairs: recall@1 "
                     f"{percent(result['recall_at_1'])}, recall@1% {percent(result['recall_at_1_percent'])}, "
                     f"MRR {percent(result['mrr'])}")
    return lines
