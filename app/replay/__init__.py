"""Browser replays: states -> poses (:mod:`app.replay.poses`) -> viser recordings
(:mod:`app.replay.record`), served by :mod:`app.replay.service` behind signed links
(:mod:`app.replay.links`, keys and signatures :mod:`app.replay.signing`)."""
