"""Writes SRC (any NIfTI nibabel reads) as NIfTI-2 with nibabel, to check arthrocut's
NIfTI-2 reader against an independent writer.

usage: write_nifti2.py SRC OUT.nii[.gz] [--big-endian]
"""

import sys

import nibabel as nib
import numpy as np

src = nib.load(sys.argv[1])
data = np.asarray(src.dataobj)
if "--big-endian" in sys.argv[3:]:
    data = data.astype(data.dtype.newbyteorder(">"))
img = nib.Nifti2Image(data, src.affine)
img.header.set_qform(src.affine, code=1)
img.header.set_sform(src.affine, code=1)
slope, inter = src.header.get_slope_inter()
if slope is not None:
    img.header.set_slope_inter(slope, inter)
nib.save(img, sys.argv[2])
assert nib.load(sys.argv[2]).header["sizeof_hdr"] == 540
