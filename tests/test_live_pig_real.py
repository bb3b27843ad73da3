"""The live labeler on a real Plug-in Gait walk with the built-in ``pig`` template (in process).

A clinical gait lab's case: ``pig_BELT_C_motion`` (35 of the 39 Plug-in Gait
markers; no forearm markers) replayed as a capture system would send it
(:meth:`~kdlabel.replay.stream.FrameSource.from_c3d`: no labels, no model
outputs, no computed points; here also forwards then backwards, twice, 1 %
occluded, two ghost points a frame, rows shuffled), to a labeler that
calibrates on it with the generic template and labels every frame after.
The file keeps two Nexus points that are neither declared outputs nor
exactly rigid with anything (``CentreOfMass``, ``CentreOfMassFloor``): they
must stay unlabeled. Before, the calibration on a 2 s window gave LFRM,
absent from the trial, the centre-of-mass point by elimination (the one
unlabeled track within the matching's loose rigid tolerance of the forearm
markers: distance std 13-24 mm against the forearm's own 1-3 mm): 2.6 %
false in every frame after calibration. And the absent RFRM, which the
calibration never saw (predicted from the template alone), took ghost
points up to 41 mm from its prediction through the wide gate: 0.12 % false
on seed 2; such markers now take a point only within their gate.
"""

from __future__ import annotations

import numpy as np
import pytest
from _shared import shared_path

from kdlabel.engine.builtin import builtin_template
from kdlabel.engine.live import LiveLabeler
from kdlabel.replay.demo_live import TruthMap
from kdlabel.replay.stream import FrameSource


@pytest.mark.parametrize("seed", [1, 2])
def test_pig_walk_builtin_template_live(seed):
    template = builtin_template("pig")
    markers = list(template.markers)
    plain = FrameSource.from_c3d(shared_path("pig_BELT_C_motion.c3d"))
    assert plain.left_out == {"model outputs": 80, "computed points": 76}
    points = np.concatenate([plain.markers_mm, plain.markers_mm[::-1]] * 2)
    src = FrameSource(points, rate_hz=plain.rate_hz, names=plain.names, occlude=0.01, ghosts=2.0,
                      seed=seed)
    truth_map = TruthMap(source_names=src.names, model_markers=markers,
                         canonical=template.marker_set.canonical)
    lab = LiveLabeler(template, background=False)
    seen = correct = false = ghost_labels = 0
    com_labels = 0
    com = {i for i, n in enumerate(src.names) if n.startswith("CentreOfMass")}
    first_labeling = None
    for fr in src.frames():
        out = lab.push(fr.points_mm, t_capture_ns=int(round(fr.index * 1e9 / src.rate_hz)))
        if out.state == "calibrating":
            continue
        if first_labeling is None:
            first_labeling = fr.index
        row_marker = truth_map.row_markers(fr.truth)          # model marker of each row, -1 none
        has = np.flatnonzero(out.index >= 0)
        got = row_marker[out.index[has]]
        seen += int((row_marker >= 0).sum())
        correct += int((got == has).sum())
        false += int((got != has).sum())
        ghost_labels += int((fr.truth[out.index[has]] < 0).sum())
        com_labels += sum(int(fr.truth[out.index[k]]) in com for k in has)
    assert first_labeling is not None and first_labeling <= 10 * src.rate_hz
    assert com_labels == 0, f"centre-of-mass points labeled in {com_labels} marker-frames"
    msg = (f"seed {seed}: {correct / seen:.3%} correct, {false / seen:.3%} false "
           f"({ghost_labels} on ghosts) from frame {first_labeling}")
    assert correct / seen >= 0.995, msg
    assert false / seen <= 0.001, msg
