"""The dataset format (LeRobotDataset v3.0 layout): writing, reading chunks, stats."""
