"""Unlabelled IMU logs without a turntable: static detection, motions, accelerometer and gyro
fits."""
