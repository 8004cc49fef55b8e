"""One evaluation, as `lidarplace evaluate` and the service's evaluate job run it: encode the sequences (or take
descriptors made elsewhere), rank as a place database built with the defaults ranks, score with a protocol and
write the report."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from lidarplace.evaluation.encoding import encode_sequence, encoder_search
from lidarplace.evaluation.protocols import Protocol
from lidarplace.evaluation.report import build_manifest, file_sha256, write_report
from lidarplace.evaluation.scoring import EvaluationError, Session, evaluate_session_pairs, evaluate_within_sequence
from lidarplace.index.database import RERANK_CANDIDATES
from lidarplace.models.encoder import Encoder
from lidarplace.scans.sequence import Sequence


def evaluate(protocol: Protocol, sequences: list[Sequence], out: Path, encoder: Encoder | None = None,
             descriptor_files: list[Path] | None = None, rerank: bool | None = None,
             candidates: int | None = None, all_pairs: bool = False, frame_period: float | None = None,
             save_descriptors: bool = False, ray: str | None = None, workers: int | None = None,
             progress: bool = True, encoded: Callable[[int, int], None] | None = None) -> dict:
    """Score `sequences` (one within-sequence, else the first as database and the second as queries, or every
    ordered pair with `all_pairs`) with `encoder`'s descriptors or those of `descriptor_files` (one per sequence)
    and write the report into `out`; returns the result.

    `rerank` None ranks as a database built with the defaults does: `candidates` (default: a database query's)
    cosine candidates re-ranked by the encoder's own distance where it has one. `encoded(done, total)`: frames
    encoded so far, of all sequences."""
    within = protocol.kind == "within-sequence"
    if within != (len(sequences) == 1):
        raise EvaluationError(f"protocol {protocol.name!r} is {protocol.kind}: give "
                              + ("one sequence" if within else "a database and a query sequence"))
    if (encoder is None) == (descriptor_files is None):
        raise EvaluationError("give an encoder or descriptor files, one of them")
    if rerank and (encoder is None or not encoder.reranks):
        raise EvaluationError("rerank needs an encoder with an exact distance of its own"
                              + ("" if encoder is None else f"; {encoder.name!r} has none"))
    rerank = encoder is not None and encoder.reranks if rerank is None else rerank
    candidates = RERANK_CANDIDATES if candidates is None else candidates
    out.mkdir(parents=True, exist_ok=True)
    if encoder is not None:
        pairs = _encode_all(encoder, sequences, rerank, ray, workers, progress, encoded)
        vectors = [vector for vector, _ in pairs]
        source = {"encoder": encoder.identity, "rerank": rerank, "candidates": candidates if rerank else None}
        if save_descriptors:
            for sequence, vector in zip(sequences, vectors, strict=True):
                np.save(out / f"descriptors_{sequence.name}.npy", vector)
            source["saved"] = [f"descriptors_{s.name}.npy" for s in sequences]
    else:
        vectors = [_load_descriptors(path) for path in descriptor_files]
        source = {"files": {str(path): file_sha256(path) for path in descriptor_files}}
    by_name = dict(zip([s.name for s in sequences], pairs, strict=True)) if rerank else {}
    search_for = (lambda db, query: encoder_search(encoder, by_name[query], by_name[db], candidates)) \
        if rerank else None
    data = {"sequences": [{"path": str(s.path), "layout": s.layout, "frames": len(s)} for s in sequences]}
    if within:
        sequence = sequences[0]
        search = search_for(sequence.name, sequence.name) if search_for else None
        result = evaluate_within_sequence(vectors[0], sequence_poses(sequence), _times(sequence, frame_period),
                                          protocol, search)
        data["times"] = "times.txt" if sequence.times is not None else f"every {frame_period} s"
    else:
        sessions = [Session(s.name, v, sequence_poses(s)) for s, v in zip(sequences, vectors, strict=True)]
        pair_search = (lambda db, query: search_for(db.name, query.name)) if search_for else None
        result = evaluate_session_pairs(sessions, protocol, None if all_pairs else [(0, 1)], pair_search)
    write_report(out, result, build_manifest(protocol, data, source))
    return result


def headline(result: dict) -> dict:
    """recall@1, max-F1 and the protocol's warnings of a result: of the one pair where one pair was scored."""
    pairs = result.get("pairs", [])
    figures = pairs[0] if len(pairs) == 1 else result
    warnings = result.get("warnings", [warning for pair in pairs for warning in pair["warnings"]])
    return {"recall_at_1": figures.get("recall_at_1"), "max_f1": figures.get("max_f1"), "warnings": warnings}


def _encode_all(encoder: Encoder, sequences: list[Sequence], keep_payloads: bool, ray, workers, progress: bool,
                encoded: Callable[[int, int], None] | None) -> list[tuple]:
    total, done, pairs = sum(len(s) for s in sequences), 0, []
    for sequence in sequences:
        pairs.append(encode_sequence(encoder, sequence, keep_payloads, progress=progress, ray=ray, workers=workers,
                                     encoded=None if encoded is None else
                                     lambda n, done=done: encoded(done + n, total)))
        done += len(sequence)
    return pairs


def _load_descriptors(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise EvaluationError(f"{path}: not a .npy descriptor array ({error})") from None


def sequence_poses(sequence: Sequence) -> np.ndarray:
    if sequence.poses is None:
        raise EvaluationError(f"{sequence.path}: the sequence has no poses; ground truth needs one pose per frame")
    return sequence.poses


def _times(sequence: Sequence, frame_period: float | None) -> np.ndarray:
    if sequence.times is not None:
        return sequence.times
    if frame_period is None or not frame_period > 0:
        raise EvaluationError(f"{sequence.path}: no times.txt; give the seconds between frames (a positive "
                              "frame_period, --frame-period on the command line)")
    return np.arange(len(sequence)) * frame_period
