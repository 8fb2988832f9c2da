"""What runs produce and keep: the versioned episode store and its checker, MCAP logs, selections, the LeRobot
writer and reader, and D_auto's export."""
