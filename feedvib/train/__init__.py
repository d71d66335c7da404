"""Training policies for the decision problem: fast recurrent PPO, ``train(config)``, plots.

Heavy imports (torch, sb3) load from the submodules, not here.
"""
