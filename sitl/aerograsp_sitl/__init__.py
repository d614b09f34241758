"""aerograsp_sitl: a PX4-faithful SITL stand-in on MuJoCo."""
