"""Behaviour-cloning fine-tuning with the real lerobot-train, its lineage, and the data-scaling subsets."""
