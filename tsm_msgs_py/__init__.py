"""tsm_msgs_py: the message contract of the twin over standard ROS 2 types (see architecture.md).

Topic names and frame ids are fixed here so the node, the monitor, the recorder and users' scripts
agree; the converters between numpy arrays and messages follow with the ROS node (issue 5).
"""
NODE_SIM = "tsm_sim"
NODE_MONITOR = "tsm_monitor"
FRAME_WORLD = "world"
FRAME_VESSEL = "vessel"
TOPIC_CLOCK = "/clock"
TOPIC_MACHINE_POSE = "/tsm/machine_pose"
TOPIC_PARTICLES = "/tsm/particles"
TOPIC_LEVEL_COUNTS = "/tsm/level_counts"
TOPIC_EFFICIENCY = "/tsm/efficiency"
TOPIC_MACHINE_MARKERS = "/tsm/machine_markers"
SERVICE_RESET = "/tsm_sim/reset"
SERVICE_PAUSE = "/tsm_sim/pause"
