"""On-device metrics of a run: region reductions, fabric, surface profile and angles, a recorder.

Every per-particle reduction runs in Warp kernels (deterministic block sums, integer atomics, or an
exact float max); only small results reach the host, as Python floats or small NumPy arrays.
"""

from .fabric import (
    N_PEAK_SIGMA,
    POROSITY_SIMPSON_INTERVALS,
    average_contact_number,
    contact_number_distribution,
    contact_number_histogram,
    n_peak,
    porosity,
    solid_volume,
)
from .recorder import QUANTITIES, Recorder
from .regions import (
    Region,
    bridge_number,
    region_contacts,
    region_count,
    region_kinetic_energy,
    region_mass,
    region_mean_contact_force,
    region_stats,
)
from .surface import (
    AOR_HIGH,
    AOR_LOW,
    AOR_MIN_R2,
    AOR_STREAM_MARGIN,
    AOR_STREAM_SPEED,
    SA_LEVEL,
    angle_of_repose,
    bin_centres,
    binned_top_heights,
    bulk_density_upper,
    deformation_index,
    flow_time,
    loss_difference,
    loss_ratio,
    mass_loss,
    profile_volume,
    shear_angle,
    slot_strip,
    strip_height,
    surface_profile,
    volumetric_loss,
)

__all__ = [
    "AOR_HIGH", "AOR_LOW", "AOR_MIN_R2", "AOR_STREAM_MARGIN", "AOR_STREAM_SPEED", "N_PEAK_SIGMA",
    "POROSITY_SIMPSON_INTERVALS", "QUANTITIES", "SA_LEVEL", "Recorder", "Region", "angle_of_repose",
    "average_contact_number", "bin_centres",
    "binned_top_heights", "bridge_number", "bulk_density_upper", "contact_number_distribution",
    "contact_number_histogram", "deformation_index", "flow_time", "loss_difference", "loss_ratio", "mass_loss",
    "n_peak", "porosity", "profile_volume", "region_contacts", "region_count", "region_kinetic_energy",
    "region_mass", "region_mean_contact_force", "region_stats", "shear_angle", "slot_strip", "solid_volume",
    "strip_height", "surface_profile",
    "volumetric_loss",
]
