"""tsm_monitor: efficiency and rates (ROS-free), the monitor node, rerun logging, MCAP record/replay.

The efficiency maths of paper Eq. 23-24 lives in tsm_sim.counting and is reused here; the monitor
node, rerun logging and MCAP recording follow.
"""
