"""Robot logs in and out: ROS bags into datasets (``pact data import``), datasets and served
robots into MCAP (``pact data export``, ``pact data record``, ``pact robot sim --record``), and
the live Foxglove view of every served robot (``pact view live``)."""
