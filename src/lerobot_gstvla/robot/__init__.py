"""The robot side: LeRobot robot and camera plugins that bring a depth camera to GST-VLA.

- ``--robot.type=so101_follower_packed_depth`` (:mod:`.packed_depth`): LeRobot's SO follower with its depth
  frames also packed into RGB images, so that they cross LeRobot's remote inference exactly.
- ``type: intelrealsense_aligned`` (:mod:`.realsense`): LeRobot's RealSense camera with its depth aligned
  to the colour image (``rs.align``), and the colour stream's K.
"""
