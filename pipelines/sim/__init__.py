"""Simulation (``pdx sim``): MuJoCo Adroit tasks, pdx's servo and privileged experts; the policy in the loop
is run by ``pipelines.evaluation.closed_loop``, and nothing here imports evaluation or learning.

Needs the optional extra ``pdx[sim]`` (mujoco, gymnasium-robotics). The simulated robot is an Adroit
task with pdx's joint servo in front of it (``robot.SimRobot``): actions are joint position
targets, like a real arm's position controller. World frame = robot base frame.
"""
