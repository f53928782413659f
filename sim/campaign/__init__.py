"""Fault campaigns at scale: Monte-Carlo and grid sweeps of in-process flights on dask.distributed.

:mod:`.spec` reads a campaign file and expands its cases; :mod:`.engine` flies them on a
dask cluster, streaming rows to disk and resuming; :mod:`.report` draws the survival maps
and the per-class summary from the stored rows. dask, pyarrow and matplotlib are imported
only where they are used.
"""

from .spec import Campaign, Case, load_campaign, packaged_campaigns

__all__ = ["Campaign", "Case", "load_campaign", "packaged_campaigns"]
