"""The model layer: units, Earth, frames and rotations, the sensor error models, the norm
observation (residual, Jacobians, noise), the turntable chain, plans, the chunk and session
types, and the error root. It imports nothing else of sysid."""
