"""Closed-loop simulation (``pdx sim``): MuJoCo Adroit tasks, scripted experts, the policy in the loop.

Needs the optional extra ``pdx[sim]`` (mujoco, gymnasium-robotics). The simulated robot is an Adroit
task with pdx's joint servo in front of it (``robot.SimRobot``): actions are joint position
targets, like a real arm's position controller. World frame = robot base frame.
"""
