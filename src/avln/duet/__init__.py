"""A second agent through the same harness: DUET-like (dual-scale graph transformer with a topological
map and global Jump actions). ``avln train duet`` trains it with the reference agent's imitation recipe;
``avln eval --agent duet --checkpoint RUN/duet.pt`` evaluates it with every input-adaptive method.

* :mod:`.map`: the episode's topological map (visited / frontier nodes, observed edges, the expert);
* :mod:`.model`: the policy (local branch, global graph-aware branch, fusion gate);
* :mod:`.agent`: the :class:`~avln.interfaces.Agent` adapter, checkpoint I/O and ``duet_factory``;
* :mod:`.train`: the training recipe on :func:`avln.agent.trainer.train_loop`;
* :mod:`.finetune`: ``avln train duet-finetune``, one multi-task fine-tune (R2R-Back, CVDN, REVERIE, SOON)
  shipped agent-only (``avln eval --agent duet --checkpoint duet_tasks``).
"""
