"""Online fine-tuning (``limt train-online``).

* ``config``: the draccus config and the settings a run resolves;
* ``trainer``: ``OnlineTrainer`` (collect / train / evaluate / checkpoint) and ``train_online``;
* ``learner``: how one method is trained (``Learner``) and the mixture sampler it draws from;
* ``buffer`` / ``sampling``: the online buffer on disk and the offline + online mixture;
* ``checkpoints``: LeRobot-layout checkpoints written atomically, and resume.
"""
