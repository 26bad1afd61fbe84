"""The map export file (``<robot>_map.json``, docs/map-export.md): one robot's polynomials in
its own start frame, with what a reader needs to place and draw them."""

from __future__ import annotations

from typing import Any


def map_export(robot_id: str, polynomials: list[dict[str, Any]], seed: int,
               frame: str | None = None) -> dict[str, Any]:
    """The export document of ``polynomials`` (:meth:`slam_core.slam.PolySlam.export_map`
    entries); ``frame`` defaults to the robot's start frame ``R_<robot>,0``."""
    return {"robot": robot_id, "frame": frame or f"{robot_id} start frame R_{robot_id},0",
            "seed": seed,
            "degree": len(polynomials[0]["coefficients"]) - 1 if polynomials else None,
            "polynomials": polynomials}
