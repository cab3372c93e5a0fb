"""Lab runs: a recording of a plan run on a real turntable turned into a sysid session.

``label``: find the dwells, rate runs and moves of an unlabelled IMU stream, match them in order
to the plan's steps and label the rows (``label_log``); ``table``: the turntable controller's
own log and its clock offset to the IMU's; ``schedule``: the step table a controller runs.
"""
