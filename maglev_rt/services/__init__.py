"""Services around the loop: control socket server and client, telemetry, web viewer; imports
``runtime``, ``config`` and ``control``, never run on the control thread.
"""
