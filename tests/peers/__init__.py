"""Real protocol peers for the driver tests: each listens on 127.0.0.1 only, simulates the
robots behind it (integrating the commands it receives in real time) and publishes their
poses, as a rosbridge server with a motion-capture system, a lab's UDP bridge or a robot on
a serial link would. Each peer runs in its own thread, is a context manager and stops by
itself on ``close()``."""
