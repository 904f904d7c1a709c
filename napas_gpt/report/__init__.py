"""Tables, figures and the markdown report of the main job."""
