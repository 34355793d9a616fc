"""Loop closure: place recognition over keyframes, geometric verification, re-anchoring."""
