"""The viewer's one hook for the what-if displays: the Reward tab's re-scoring table and
paths (:mod:`app.rescore_view`) and the Train tab's card (:mod:`app.train_card`)."""

from __future__ import annotations


def publish(viewer, frame) -> None:
    """Called by the viewer's publisher at its gui rate: make the views on first use, then update them."""
    views = viewer.__dict__.get("whatif_views")
    if views is None:
        from .rescore_view import RescoreView
        from .train_card import TrainCard

        tabs, s = viewer.panels.tabs, viewer.session
        views = viewer.whatif_views = (RescoreView(viewer.server, tabs["Reward"], s),
                                       TrainCard(viewer.server, tabs["Train"], s))
    for view in views:
        view.update(frame)
