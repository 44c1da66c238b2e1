"""Campaigns of many dives: one task per dive, on a Dask cluster (local by default)."""
from vbm.batch.campaign import Campaign, Dive, load_campaign
from vbm.batch.dive import DiveOutcome, dive_is_complete, run_dive
from vbm.batch.runner import run_campaign

__all__ = ["Campaign", "Dive", "DiveOutcome", "load_campaign", "run_dive", "dive_is_complete",
           "run_campaign"]
