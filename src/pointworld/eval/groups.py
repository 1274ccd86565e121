"""Evaluation by group: the A.8 metrics of each clip category and each behaviour, with ratios to a reference.

A group is the set of clips sharing one value of a metadata key (`category`: rigid, articulated, ...;
`behaviour`: drag, grasp_lift, ...). Each group gets the same summary as the whole set (metrics.
MetricAccumulator.summary over its clips only: means of per-clip numbers, so a group number is exactly what
evaluating that group's clips alone would report) plus, for every model but the reference, its l2 and
l2_moved over the reference's on the same clips with the paired bootstrap interval (metrics.ratio_with_ci).
"""

from __future__ import annotations

from typing import Any

from pointworld.eval.metrics import SPLITS, MetricAccumulator, ratio_with_ci

GROUP_KEYS: tuple[str, ...] = ("category", "behaviour")  # clip metadata keys the evaluation groups by
UNKNOWN = "unknown"  # group name of clips whose metadata lacks the key (e.g. real clips without a behaviour)


def clip_group(metadata: dict[str, Any], key: str) -> str:
    """The clip's group name under `key`: its metadata value as a string, or UNKNOWN when absent."""
    value = metadata.get(key)
    return UNKNOWN if value is None or value == "" else str(value)


def subset(acc: MetricAccumulator, indices: list[int]) -> MetricAccumulator:
    """A MetricAccumulator holding only the clips at `indices` (in that order)."""
    out = MetricAccumulator()
    for split in SPLITS:
        out.curves[split] = [acc.curves[split][i] for i in indices]
    out.clip_ids = [acc.clip_ids[i] for i in indices]
    return out


def group_indices(groups: list[str]) -> dict[str, list[int]]:
    """{group name: indices of its clips}, names sorted; `groups` holds one name per clip."""
    out: dict[str, list[int]] = {}
    for i, name in enumerate(groups):
        out.setdefault(name, []).append(i)
    return dict(sorted(out.items()))


def grouped_summaries(
    accumulators: dict[str, MetricAccumulator], groups: list[str], reference: str | None
) -> dict[str, dict[str, Any]]:
    """{model: {group: summary}} for every model; all accumulators hold the same clips in the same order.

    groups: one group name per clip. Every model but `reference` (when it is among the accumulators) also
    gets 'l2_vs_<reference>' and 'l2_moved_vs_<reference>' in each group (ratio, 95 % paired bootstrap
    interval over that group's clips, number of clips with both numbers defined).
    """
    for name, acc in accumulators.items():
        if acc.num_clips != len(groups):
            raise ValueError(f"groups: expected one name per clip ({acc.num_clips} for {name}), got {len(groups)}")
    index = group_indices(groups)
    ref = accumulators.get(reference) if reference is not None else None
    out: dict[str, dict[str, Any]] = {}
    for name, acc in accumulators.items():
        blocks: dict[str, Any] = {}
        for group, indices in index.items():
            part = subset(acc, indices)
            block = part.summary()
            if ref is not None and name != reference:
                ref_part = subset(ref, indices)
                for split, key in (("all", "l2"), ("moved", "l2_moved")):
                    block[f"{key}_vs_{reference}"] = ratio_with_ci(part.per_clip(split), ref_part.per_clip(split))
            blocks[group] = block
        out[name] = blocks
    return out

