import numpy as np
import roma
import torch

from mmar.body import rotations as rot


def test_6d_column_layout():
    R = roma.random_rotmat(10, dtype=torch.float64)
    sixd = rot.rotmat_to_6d(R)
    expected = torch.stack(
        [R[:, 0, 0], R[:, 1, 0], R[:, 2, 0], R[:, 0, 1], R[:, 1, 1], R[:, 2, 1]], dim=-1
    )
    torch.testing.assert_close(sixd, expected)


def test_6d_round_trip_any_shape():
    R = roma.random_rotmat((4, 5, 22), dtype=torch.float64)
    torch.testing.assert_close(rot.sixd_to_rotmat(rot.rotmat_to_6d(R)), R)
    aa = roma.random_rotvec((3, 7), dtype=torch.float64)
    torch.testing.assert_close(rot.sixd_to_axis_angle(rot.axis_angle_to_6d(aa)), aa)


def test_gram_schmidt_on_non_orthonormal_input():
    sixd = torch.tensor([[2.0, 0.0, 0.0, 1.0, 3.0, 0.0]], dtype=torch.float64)
    R = rot.sixd_to_rotmat(sixd)
    torch.testing.assert_close(R[0], torch.eye(3, dtype=torch.float64))


def test_matches_official_conventions(reference_dir):
    ref = np.load(reference_dir / "rot6d_reference.npz", allow_pickle=False)
    t = {k: torch.from_numpy(ref[k]) for k in ref.files if k != "README"}
    torch.testing.assert_close(rot.rotmat_to_6d(t["R"]), t["sixd"], atol=1e-7, rtol=0)
    torch.testing.assert_close(rot.sixd_to_rotmat(t["sixd"]), t["R_from_sixd"], atol=1e-6, rtol=0)
    torch.testing.assert_close(
        rot.sixd_to_rotmat(t["sixd_noisy"]), t["R_from_sixd_noisy"], atol=1e-6, rtol=0
    )
    torch.testing.assert_close(rot.axis_angle_to_rotmat(t["aa"]), t["R_from_aa"], atol=1e-5, rtol=0)
    torch.testing.assert_close(
        rot.rotmat_to_axis_angle(t["R_from_aa"]), t["aa_from_R"], atol=1e-5, rtol=0
    )
    torch.testing.assert_close(rot.axis_angle_to_6d(t["aa"]), t["sixd_from_aa"], atol=1e-5, rtol=0)
    torch.testing.assert_close(
        rot.sixd_to_axis_angle(t["sixd_from_aa"]), t["aa_from_sixd"], atol=1e-5, rtol=0
    )


def test_wrap_axis_angle_maps_beyond_pi_to_the_other_side():
    aa = torch.tensor([[0.0, 0.0, np.pi + 0.1]], dtype=torch.float64)
    torch.testing.assert_close(
        rot.wrap_axis_angle(aa), torch.tensor([[0.0, 0.0, -(np.pi - 0.1)]], dtype=torch.float64)
    )


def test_relative_rotation_of_constant_is_identity():
    R = roma.random_rotmat(3, dtype=torch.float64)
    torch.testing.assert_close(
        rot.relative_rotation(R, R), torch.eye(3, dtype=torch.float64).expand(3, 3, 3)
    )
