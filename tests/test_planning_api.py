"""The planning package's public surface: what docs/internal-api.md names exists and is documented.

Why: other parts (the service, the demo, user scripts) import these names;
a rename or a missing export breaks them silently until run time. Every
public function must also say its frame and units (docs/architecture.md, Frames, units, time).
"""

from __future__ import annotations

import inspect

import service.planning as planning

#: docs/internal-api.md "Planning"
REQUIRED = ["shortest_path", "path_lengths", "DubinsPath", "plan_route", "plan_safe_path", "NoSafePath",
            "orbit", "sample_route", "SampledMission", "mission_items", "MissionItemInt", "write_plan",
            "read_plan", "Plan", "Route"]
#: words of which a geometric docstring names at least one
UNITS = ("ENU", "metres", " m ", " m)", "(m)", " m,", "m/s", "rad", "degrees", "MAVLink", "1e-7")


def test_required_names_are_exported():
    for name in REQUIRED:
        assert name in planning.__all__ and hasattr(planning, name), name
    for name in planning.__all__:
        assert hasattr(planning, name), name


def test_contract_dubins_path_shape():
    p = planning.shortest_path((0.0, 0.0, 0.0), (100.0, 20.0, 1.0), 25.0)
    assert isinstance(p.length, float) and p.word in ("LSL", "RSR", "LSR", "RSL", "RLR", "LRL")
    assert len(p.segments) == 3 and abs(sum(p.segments) - p.length) < 1e-12
    assert p.sample(5.0).shape[1] == 3


def test_public_functions_state_frame_and_units():
    for name in planning.__all__:
        obj = getattr(planning, name)
        doc = inspect.getdoc(obj) or ""
        assert doc.strip(), f"{name} has no docstring"
        if inspect.isfunction(obj):
            assert any(u in doc for u in UNITS), f"{name}'s docstring names no frame or unit"
