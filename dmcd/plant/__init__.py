"""The simulated plant: the cart of docs/model.md §1: two motors, backlash, friction, encoders."""

from dmcd.plant.cart import MAX_MODE_ITERATIONS, Cart
from dmcd.plant.params import SUBSTEPS_MAX, CartParams

__all__ = ["MAX_MODE_ITERATIONS", "SUBSTEPS_MAX", "Cart", "CartParams"]
