"""The SLPR agent (Section 3.2 and 4.4 of the paper): routing environment, PPO, training per task.

Layers, each knowing nothing of the one above it:
``rewards`` (Eq. 17-22 on arrays) -> ``batched_env`` (N routing episodes in numpy, the hot path)
-> ``gym_env`` (gymnasium door for interop and tests); ``ppo`` (knows nothing of pipes);
``agent`` (train a route for a task: best clean route, checkpoints, fine-tuning).

One policy per engine (beyond the paper): ``task_sampler`` (random port pairs of an engine) ->
``pretrain`` (PPO over them, best held-out weights) -> ``engine_model`` (the saved model and its
engine signature) -> ``rollout_search`` / ``engine_routing`` (best-of-K rollouts for a task, a
short fine-tune when none is valid).
"""
