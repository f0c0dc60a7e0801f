"""campaign: Monte Carlo campaigns of one base mission on dask.distributed.

Owns CAMPAIGN.yaml and each run's drawn values (`spec`), flying the runs on a cluster and
resuming (`runner`), and the campaign's summary and page (`report`).

May import: `outputs`, `sim` and everything below them.
"""
