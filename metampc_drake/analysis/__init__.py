"""Analysis of logged runs: race figures (:mod:`.metrics`), plots of one run (:mod:`.plotting`), the
paper's figures (:mod:`.figures`) and pictures of the diagrams (:mod:`.diagram_pictures`)."""
