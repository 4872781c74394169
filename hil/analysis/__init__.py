"""After a run: the strict log reader and assertions, reports, latency, benchmarks, the valve campaign,
the paper's figures."""
