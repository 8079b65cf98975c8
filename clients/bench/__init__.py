"""The service's benchmarks and its soak, tools that run the deployment as `pds up` does:
`pds bench loop` (`loop.py`), `pds bench viz` (`viz.py`) and `pds soak` (`soak.py`)."""
