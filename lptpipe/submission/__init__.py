"""Challenge submission writer and validator."""
