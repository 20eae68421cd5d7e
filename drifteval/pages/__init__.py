"""Pages: what composes the numbers of :mod:`drifteval.analysis` and the figures of
:mod:`drifteval.plots` into something to read. This layer sits above both; neither imports it.

- :mod:`drifteval.pages.report`: the self-contained HTML report of a campaign (a Jinja2
  template in ``templates/``);
- :mod:`drifteval.pages.sensitivity`: a Morris screening's tables and figures written into its
  campaign folder, and its section of figures and headline table.
"""
