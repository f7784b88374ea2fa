"""splinegon SITL stub: a MAVLink fixed-wing autopilot with a simulated world, sensors and faults.

It alone knows the true obstacles; it never imports the mapper.
"""
