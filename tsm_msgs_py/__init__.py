"""tsm_msgs_py: the message contract of the twin over standard ROS 2 types (see docs/architecture.md).

Topic names, types, QoS, frame ids and array layouts live in :mod:`tsm_msgs_py.contract` (ROS-free) and
are re-exported here; :mod:`tsm_msgs_py.convert` turns numpy arrays into messages and back (needs the
ROS message packages); :mod:`tsm_msgs_py.definitions` builds the concatenated ros2msg definition texts
that MCAP schemas need (reads the installed .msg files, no rclpy).
"""
from .contract import (  # noqa: F401
    BEST_EFFORT, COUNT_COLUMNS, COUNT_COLUMNS_V1, COUNT_DIM_LABELS, COUNT_GANGUE, COUNT_PASSED, COUNT_PRESENT,
    COUNT_PRESENT_GANGUE, COUNT_PRESENT_SORTED,
    COUNT_SORTED, EFFICIENCY_ROWS, FRAME_VESSEL, FRAME_WORLD, NODE_MONITOR,
    NODE_SIM, PARTICLE_DTYPE, PARTICLE_FIELDS, POINT_STEP, RELIABLE, SERVICE_PAUSE, SERVICE_RESET,
    SERVICE_TYPE_PAUSE, SERVICE_TYPE_RESET, STATE_FALLING, STATE_IN_MACHINE, STATE_LEFT, STATE_LOST,
    STATE_NAMES, TOPIC_CLOCK, TOPIC_EFFICIENCY, TOPIC_LEVEL_COUNTS, TOPIC_MACHINE_MARKERS,
    TOPIC_MACHINE_POSE, TOPIC_PARTICLES, TOPICS, TRANSIENT_LOCAL, VOLATILE, TopicSpec,
    SENSOR_TOPICS, consumer_qos, efficiency_columns, efficiency_dim_labels, message_class, pack_counts, pack_particles,
    particle_fields, qos_profile, split_sec,
    topic_spec,
)
from .definitions import message_definition  # noqa: F401
