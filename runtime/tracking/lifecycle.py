"""The track lifecycle (MUTR3D's; docs/formats.md, "The tracker lifecycle"): which decoder rows are born, which
tracks count a miss or are removed, and the cap on the table. Pure functions: the Tracker owns the state."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.tracking.graphs import DecoderOutput
from runtime.tracking.suppression import duplicates, row_scores
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.track_table import TrackTable


@dataclass(frozen=True)
class Lifecycle:
    """The table after one frame's decoder output."""

    tracks: TrackTable  # carried tracks that survive, then this frame's births
    hidden: np.ndarray  # [T] bool, duplicates of this frame (thresholds.nms_radius): not shown
    next_id: int  # the id counter after this frame's births
    capped: bool  # the max_tracks cap dropped rows this frame


def update_tracks(tracks: TrackTable, out: DecoderOutput, thresholds: TrackerThresholds, num_queries: int,
                  next_id: int) -> Lifecycle:
    """Misses below `keep`, reset at `birth`, removal at `max_misses`, births at `birth`, then at most
    `max_tracks` tracks stay, the highest scores. Every surviving track takes the decoder's new query, reference
    point and box for its row. With nms_radius, duplicates count as misses and are not born (`duplicates`)."""
    th, q = thresholds, num_queries
    score, label = row_scores(out.logits)  # [N], [N]

    def rows(sel, ids, misses):
        return TrackTable(out.query[sel], out.ref[sel], out.boxes[sel], score[sel], label[sel], ids, misses)

    born = np.flatnonzero(score[:q] >= th.birth)
    track_score = score[q:]
    dup = np.zeros(len(track_score), bool)
    if th.nms_radius > 0:
        dup, born = duplicates(np.asarray(out.boxes)[:, :2], score, label, born, q, th)
    misses = np.where((track_score >= th.birth) & ~dup, 0, tracks.misses + ((track_score < th.keep) | dup))
    carried = rows(slice(q, None), tracks.id, misses.astype(np.int64))
    alive = carried.misses < th.max_misses
    carried, dup = carried.select(alive), dup[alive]

    kept_tracks, kept_births = cap_masks(carried.score, score[born], th.max_tracks)
    carried, dup, born = carried.select(kept_tracks), dup[kept_tracks], born[kept_births]
    ids = np.arange(next_id, next_id + len(born), dtype=np.int64)
    return Lifecycle(carried.concat(rows(born, ids, np.zeros(len(born), np.int64))),
                     np.concatenate([dup, np.zeros(len(born), bool)]), next_id + len(born),
                     len(kept_tracks) + len(kept_births) > th.max_tracks)


def cap_masks(track_score: np.ndarray, birth_score: np.ndarray, cap: int) -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks over the carried tracks and the births that keep the `cap` highest scores; among equal
    scores an older track stays, and a birth that does not make it takes no id."""
    total = len(track_score) + len(birth_score)
    kept = np.ones(total, bool)
    if total > cap:
        kept[np.argsort(-np.concatenate([track_score, birth_score]), kind="stable")[cap:]] = False
    return kept[:len(track_score)], kept[len(track_score):]
