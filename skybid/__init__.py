"""skybid's shared wire formats: the MAVLink codec, frame conversions, endpoint URLs and autopilot flavours.

This is the one small package that `simvehicle`, `onboard` and `bridge` all import. It imports none of them.
"""
