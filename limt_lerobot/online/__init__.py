"""Online fine-tuning: the online buffer, its sampling, and the online loop."""
