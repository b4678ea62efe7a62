"""Drake's own cart-pole (``drake/examples/multibody/cart_pole/cart_pole.sdf``) with a task.

The model file's cart-pole is a continuous ``MultibodyPlant``: a 10 kg cart on a prismatic joint
(actuated, force u in N), a 1 kg point mass 0.5 m down a massless pole on an unactuated revolute
joint; state x = [cart position (m), pole angle θ (rad, 0 hanging, π upright), their rates].  A task
changes four physical parameters the nominal model (the file's own) does not know: a payload on
the cart and one at the pole's tip (kg, added to the bodies' masses), viscous friction of the
cart's rail (N·s/m) and of the pole's pin (N·m·s), set in the plant's context as the
MultibodyPlant's own parameters (``SetMass``, ``SetDampingVector``).
"""

from __future__ import annotations

from dataclasses import dataclass

from pydrake.common import FindResourceOrThrow
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

__all__ = ["CART_POLE_SDF", "CartPoleTask", "cart_pole_plant", "task_context"]

CART_POLE_SDF = "drake/examples/multibody/cart_pole/cart_pole.sdf"


@dataclass(frozen=True)
class CartPoleTask:
    """Payloads (kg) on the cart and at the pole's tip, rail and pin friction (N·s/m, N·m·s)."""

    cart_payload: float = 0.0
    pole_payload: float = 0.0
    cart_damping: float = 0.0
    pole_damping: float = 0.0

    def __post_init__(self):
        for name in ("cart_payload", "pole_payload", "cart_damping", "pole_damping"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value == value and 0.0 <= value < float("inf")):
                raise ValueError(f"{name} must be a finite non-negative number, got {value!r}")

    @property
    def label(self) -> str:
        return (f"cart+{self.cart_payload:g}kg pole+{self.pole_payload:g}kg rail {self.cart_damping:g}Ns/m "
                f"pin {self.pole_damping:g}Nms")

    def as_dict(self) -> dict:
        return {"cart_payload": self.cart_payload, "pole_payload": self.pole_payload,
                "cart_damping": self.cart_damping, "pole_damping": self.pole_damping}


def cart_pole_plant() -> MultibodyPlant:
    """Drake's cart-pole model file as a continuous, finalized MultibodyPlant."""
    plant = MultibodyPlant(time_step=0.0)
    Parser(plant).AddModels(FindResourceOrThrow(CART_POLE_SDF))
    plant.Finalize()
    return plant


def task_context(plant: MultibodyPlant, task: CartPoleTask):
    """A context of ``plant`` with the task's parameters (the model file's masses plus payloads)."""
    context = plant.CreateDefaultContext()
    cart, pole = plant.GetBodyByName("Cart"), plant.GetBodyByName("Pole")
    cart.SetMass(context, cart.default_mass() + task.cart_payload)
    pole.SetMass(context, pole.default_mass() + task.pole_payload)
    plant.GetJointByName("CartSlider").SetDampingVector(context, [task.cart_damping])
    plant.GetJointByName("PolePin").SetDampingVector(context, [task.pole_damping])
    return context
