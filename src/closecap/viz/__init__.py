"""Pictures of a capture: overlays, renders, the HTML report and its 3D viewer."""
