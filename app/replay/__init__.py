"""Browser replays: states -> poses (:mod:`app.replay.poses`) -> viser recordings (:mod:`app.replay.record`)."""
