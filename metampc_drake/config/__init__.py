"""The configuration of the main job: its defaults (:mod:`.defaults`)."""
