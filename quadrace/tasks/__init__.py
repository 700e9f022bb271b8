"""Tasks = pure functions of states and a track: reward, observation, termination (no simulator inside)."""
