"""The research diagnostics behind docs/experiments.md, one module each, run with
``python -m lerobot_gstvla.experiments.<name> --help`` (not console commands: the user's commands are
in ``lerobot_gstvla.scripts``):

- ``compare``: several ``gstvla-demo`` runs side by side (success, DA-CoT, held-out L_flow);
- ``confidence``: the DA-CoT at reset of a ``lerobot-eval --policy.cot_log`` run against success;
- ``handover``: success when the scripted expert executes the first K steps of each episode;
- ``probe``: whether the task object's c1 is readable from a checkpoint's frozen Gaussian tokens;
- ``visibility``: how many resets show the goal marker and the named cube in the first frame.
"""
