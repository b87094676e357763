from hclsm.kernels.ssm_scan import (
    selective_scan,
    selective_scan_ref,
    selective_state_update,
    selective_state_update_ref,
)

__all__ = ["selective_scan", "selective_scan_ref", "selective_state_update", "selective_state_update_ref"]
