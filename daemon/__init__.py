"""mocapd's processing side: everything after the camera (see DESIGN.md, "Layout")."""
