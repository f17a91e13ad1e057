"""closed_loop: highway-env scenarios, the front-camera renderer, the expert, logs and the closed loop."""
import os

# highway-env calls pygame.init(), which also opens an audio device; nothing here plays sound, and on
# a headless machine SDL's audio probe prints "XDG_RUNTIME_DIR is invalid" as an error
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
