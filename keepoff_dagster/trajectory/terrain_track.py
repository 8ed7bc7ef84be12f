"""The terrain-labelled trajectory: each audio prediction placed where its wheel was.

A prediction covers one clip of one microphone; it is placed at the microphone's wheel at the
clip's start, centre and end times (from the fused poses), so a painter can draw the stretch of
ground the clip heard, with the class probabilities and the winning class's confidence.
"""

from __future__ import annotations

from collections.abc import Sequence as Seq

import numpy as np
import pandas as pd

from keepoff_dagster.formats.sequence import TERRAINS, Microphone
from keepoff_dagster.trajectory.frames import vehicle_to_world
from keepoff_dagster.trajectory.fusion import interpolate_poses


def label_track(predictions: pd.DataFrame, fused: pd.DataFrame, microphones: Seq[Microphone]) -> pd.DataFrame:
    """Per clip and microphone: its wheel's positions at start/centre/end, its terrain, probabilities and confidence.

    `predictions` has the classify-audio columns (t_start_us, t_end_us, channel, terrain, p_*).
    Clips outside the fused trajectory's time span are dropped (nothing says where they were).
    """
    mounts = {m.channel: m for m in microphones}
    unknown = sorted(set(predictions["channel"].unique()) - set(mounts))
    if unknown:
        raise ValueError(f"audio channels {unknown} have no microphone in sequence.json")
    inside = (predictions["t_start_us"] >= fused["timestamp"].iloc[0]) & (predictions["t_end_us"] <= fused["timestamp"].iloc[-1])
    frame = predictions.loc[inside].reset_index(drop=True)
    centre = (frame["t_start_us"].to_numpy() + frame["t_end_us"].to_numpy()) // 2
    out = pd.DataFrame({"timestamp": centre, "t_start_us": frame["t_start_us"], "t_end_us": frame["t_end_us"]})
    out["channel"] = frame["channel"].to_numpy()
    out["microphone"] = [mounts[c].name for c in out["channel"]]
    forward = np.array([mounts[c].mount.x for c in out["channel"]])
    right = np.array([mounts[c].mount.y for c in out["channel"]])
    for suffix, stamps in (("_start", frame["t_start_us"].to_numpy()), ("", centre), ("_end", frame["t_end_us"].to_numpy())):
        poses = interpolate_poses(fused, stamps)
        out[f"x{suffix}"], out[f"y{suffix}"] = vehicle_to_world(
            poses["x"].to_numpy(), poses["y"].to_numpy(), poses["yaw"].to_numpy(), forward, right
        )
        if not suffix:
            out["yaw"] = poses["yaw"].to_numpy()
    out["terrain"] = frame["terrain"].to_numpy()
    probabilities = frame[[f"p_{t}" for t in TERRAINS]].to_numpy()
    for k, terrain in enumerate(TERRAINS):
        out[f"p_{terrain}"] = probabilities[:, k]
    out["confidence"] = probabilities.max(axis=1)
    return out
