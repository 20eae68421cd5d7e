"""The exceptions of launching a campaign, in one module that imports nothing of drifteval, so
:mod:`drifteval.campaign.launch`, :mod:`drifteval.campaign.pool.dask` and the command line
share them without importing each other."""

from __future__ import annotations


class CampaignError(RuntimeError):
    """The campaign cannot go ahead (spec changed, folder not a campaign); nothing was run."""


class LaunchArgumentError(ValueError):
    """An argument of :func:`~drifteval.campaign.launch.launch` that does not fit; ``argument``
    names it."""

    def __init__(self, argument: str, message: str) -> None:
        self.argument = argument
        super().__init__(message)


class DaskBackendError(CampaignError):
    """The Dask cluster cannot be used (unreachable, no workers, other code) or failed."""
