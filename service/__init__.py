"""splinegon service: the MAVLink mission service and its pure navigation and planning cores."""
