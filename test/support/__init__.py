"""Helpers shared by the tests, imported as ``support.<module>`` (``test/`` is on pytest's ``pythonpath``,
set in setup.cfg): the repository's paths, ROS graphs in process, a fed stitcher, synthetic bags, synthetic
flights, a CPU spinner and the launch file's names."""
