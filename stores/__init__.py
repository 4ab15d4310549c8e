"""The Zarr v3 campaign store: its layout, commit protocol and locks are private modules;
``CampaignStore`` is the one door. It imports only ``pipeline.core`` of the project."""

from stores._campaign import CampaignStore, StoreError
from stores._layout import variable_attrs

__all__ = ["CampaignStore", "StoreError", "variable_attrs"]
