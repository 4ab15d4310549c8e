"""The Zarr v3 campaign store: its layout, commit protocol and locks are private modules;
``CampaignStore`` is the one door; its readers return the records of ``pipeline.core``
(``FrameIndex``, ``Series``, ``Detections``). It imports only ``pipeline.core`` of the project."""

from stores._campaign import CampaignStore, CorruptFrameError, StoreError, StoreNotFoundError
from stores._layout import variable_attrs

__all__ = ["CampaignStore", "CorruptFrameError", "StoreError", "StoreNotFoundError", "variable_attrs"]
