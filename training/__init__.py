"""SCRIMP trainer (torch): network, PPO + imitation learning, centralized expert.

Not built yet: it arrives with the issue "The SCRIMP trainer".
"""
