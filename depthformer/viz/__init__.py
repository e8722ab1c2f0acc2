"""Visual outputs: colourised depth, cost-volume figures (paper Figs. 3 and 5), PLY point
clouds, and the atomic file writes every output goes through."""
