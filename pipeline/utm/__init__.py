"""UTM interfaces: geodetic frame, GeoJSON buildings, ASTM F3548 operational intents, deconfliction."""
