"""The V2I-HD network, split the way it deploys: the roadside half on the RSU, the rest on the vehicle."""
