"""The fault campaigns, in a room of their own beside the flywheel and experiment flows they attack, one module
per kind of fault: `kills` (SIGKILL a real flywheel at seeded random moments and resume it; a Prefect server
restarted mid-flow), `damage` (damaged files and full disks), `outages` (a VLM endpoint that dies or fails
mid-collection), `fuzz` (fuzzed configs), and `page` (the reliability page's summary table). `veritas reliability
...` runs them; docs/reliability.md shows their counts."""
