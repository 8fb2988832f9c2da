"""Best-of-N steering: one episode (episode.py), the episode specs of a batch (specs.py), batches of them in
workers committed to the store (batch.py)."""
