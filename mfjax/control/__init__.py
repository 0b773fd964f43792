"""Closed-loop control: turning model predictions into gripper actions."""
