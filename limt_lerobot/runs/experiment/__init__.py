"""``limt experiment``: methods x seeds under one budget, the paper's results table and figures.

- ``config``: the draccus schema of an experiment file (``ExperimentConfig``), file inheritance (``base``), and
  the resolved ``Experiment`` / ``Method`` the runner executes;
- ``starts``: each method's policy config and start checkpoint (lerobot-train, fresh, shared parts);
- ``runner``: every (method, seed) as resumable phases (pretrain, online, record) into one result file each;
- ``report`` / ``markdown`` / ``figures``: results.json, results.md and the figures, from the result files alone;
- ``command``: the ``limt experiment`` entry point.
"""
