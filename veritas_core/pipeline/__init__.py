"""The flywheel's steps as plain functions (flywheel.py) and the paper's experiments built from them
(experiments.py); flows/ and tasks/ wrap them for Prefect."""
