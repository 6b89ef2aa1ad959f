"""The maps: decode an image, turn the model's disparity into the asked quantity, encode the answer."""
