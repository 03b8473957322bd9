"""Pictures: 2D boxes on frames, bird's-eye grid maps, contact sheets, the paper's
Figure 4 histograms and loss curves (:mod:`.plots`)."""
