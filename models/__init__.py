"""Learned parts (torch only): the Chain-of-Affordance policy and its action head.

This package never imports mujoco, pinocchio or ompl (checked by tests/test_layout.py).
"""
