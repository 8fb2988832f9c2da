"""The fault campaigns, in a room of their own beside the flywheel and experiment flows they attack: `kills`
(SIGKILL a real flywheel at seeded random moments and resume it), `faults` (damaged files, full disks, outside
services going down, fuzzed configs). `veritas reliability ...` runs them; docs/reliability.md shows their counts."""
