"""Learned switching policies (Stable-Baselines3) for coalenv.

Training and evaluation commands build on the environments; the RL extra
(``pip install torch==2.13.0 && pip install 'coalenv[rl]'``) provides the
dependencies.
"""
