"""The one place that knows MAVLink and PX4: links, typed messages, frame conversions."""
