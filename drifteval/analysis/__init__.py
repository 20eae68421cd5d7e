"""Analysis of stored runs and campaigns.

- :mod:`drifteval.analysis.stability`: local stability (eigenvalues of the linearised
  single-track model) and steering authority along a trace (paper Sec. VI-A);
- :mod:`drifteval.analysis.stats`: loading a campaign's run rows, Table I, bootstrap confidence
  intervals of medians and paired MPC-vs-ESC tests;
- :mod:`drifteval.analysis.report`: the self-contained HTML report of a campaign.
"""
