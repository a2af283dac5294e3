"""Online fine-tuning (``limt train-online``).

* ``config``: the draccus config and the settings a run resolves;
* ``trainer``: ``OnlineTrainer`` (collect / train / evaluate / checkpoint) and ``train_online``;
* ``run_start``: where a run starts (a fresh run or the last complete checkpoint) and its policy config;
* ``learner``: how one method is trained (``Learner``) and the mixture sampler it draws from;
* ``buffer`` / ``buffer_chunk`` / ``sampling``: the online buffer on disk, one chunk of it (its episodes and
  metadata) and the offline + online mixture;
* ``checkpoints``: LeRobot-layout checkpoints written atomically, and resume.
"""
