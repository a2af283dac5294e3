"""The domain: tasks, their instructions and success rules, the scene's facts, the paper's rewards."""
