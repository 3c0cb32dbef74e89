"""The SCRIMP trainer (torch): the network, PPO + imitation learning, the centralized expert.

- ``training.network``: SCRIMPNet (the paper's and the compact preset), the module the exporter turns
  into the three ONNX graphs;
- ``training.train``: the loop of ``scrimp-train`` (``training.cli``), PPO iterations (rollouts of batched
  worlds from ``scrimp_runtime.env``, GAE, clipped PPO, DAgger labels) and imitation iterations (behaviour
  cloning on the expert's demonstrations), with resumable checkpoints; the parts it calls each in a file
  named for what it does (``config``, ``clock``, ``agents``, ``rollouts``, ``workers``, ``replay``, ``ppo``,
  ``imitation``, ``evaluation``, ``checkpoints``, ``device``, ``progress``, ``plots``);
- ``training.demonstrations``: the store of expert demonstrations kept across iterations and runs;
- ``training.expert``: the centralized planner (CBS / ECBS with PIBT and LaCAM fallbacks, no torch)
  that labels states and solves instances, also a reference row of ``scrimp-eval --expert``.

Everything the trainer knows about the world (maps, rules, rewards, observations) comes from
``scrimp_runtime``, so training and deployment share one implementation of each rule.
"""
