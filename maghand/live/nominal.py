"""The nominal forward model of an exported run (its marker frequencies and coil layout), shared by the adapter's
estimators and its start-up warm-up."""

from __future__ import annotations


def forward_for(meta: dict, side: str = "right", noise_v: float | None = None):
    """The nominal forward model of a run: its marker frequencies and coil layout, one hand side."""
    from maghand.forward.model import ForwardModel
    from maghand.layout import CoilArray

    layout = meta.get("coil_layout", {})
    return ForwardModel.for_layout(
        meta["marker_frequencies_hz"],
        layout.get("pitch_m", CoilArray.pitch),
        layout.get("radius_m", CoilArray.radius),
        side,
        noise_v,
    )
