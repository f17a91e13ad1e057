"""closed_loop: highway-env scenarios, the front-camera renderer, the expert, logs and the closed loop."""
