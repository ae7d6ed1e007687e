"""Mission geometry: the lander's flyover and the naive rover's coverage path -> poses."""
