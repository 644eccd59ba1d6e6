"""Pure maths: categorical projection and losses, Gaussian fusion, Polyak averaging, discounted returns."""
