"""The passive awareness experiment (paper Section 6.2, Fig. 4): sizes, stages, report."""
