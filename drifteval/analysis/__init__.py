"""Analysis of stored runs and campaigns: numbers (the figures are :mod:`drifteval.plots`,
the pages that compose both :mod:`drifteval.pages`).

- :mod:`drifteval.analysis.stability`: local stability (eigenvalues of the linearised
  single-track model) and steering authority along a trace (paper Sec. VI-A);
- :mod:`drifteval.analysis.stats`: loading a campaign's run rows, Table I for any number of
  arms, bootstrap confidence intervals of medians, exact binomial intervals of counts, and
  paired Wilcoxon tests of every arm against the baseline arm (Holm-corrected);
- :mod:`drifteval.analysis.sensitivity`: Morris screening of a campaign's ``[sensitivity]``
  design (SALib);
- :mod:`drifteval.analysis.calibration`: fitting car parameters to the paper's figures
  (optuna), with the held-out Table I;
- :mod:`drifteval.analysis.s3_sides`: S3's left and right escapes compared by their optimal costs.
"""
