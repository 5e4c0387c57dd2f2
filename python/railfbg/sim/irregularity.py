"""Random vertical track profile from standard one-sided spatial PSDs, seeded.

PSDs are one-sided in the spatial angular frequency Omega (rad/m): the profile variance is
``integral_0^inf S(Omega) dOmega`` and S is in m^2/(rad/m).

- FRA (US Federal Railroad Administration, classes 1-6):
  ``S = k A_v Omega_c^2 / (Omega^2 (Omega^2 + Omega_c^2))`` with A_v in cm^2 rad/m, Omega_c =
  0.8245 rad/m and the customary k = 0.25 (``Irregularity.scale``).
- ORE B176 (European, low/high disturbance):
  ``S = A Omega_c^2 / ((Omega^2 + Omega_r^2)(Omega^2 + Omega_c^2))``, Omega_c = 0.8246,
  Omega_r = 0.0206 rad/m, A = 4.032e-7 / 1.080e-6 m rad.
- Chinese trunk lines (60 kg/m continuously welded rail, vertical profile of the left or right
  rail): ``S(f) = A (f^2 + B f + C) / (f^4 + D f^3 + E f^2 + F f + G)`` in mm^2/(1/m) with f in
  cycles/m; coefficients of Table 1 of "Method of equivalency transform for power spectrum
  density of track irregularity on central line from on left/right rail", Journal of Traffic
  and Transportation Engineering (Chang'an University) 2002, no. 3
  (http://transport.chd.edu.cn/article/id/200203006). Converted here to rad/m:
  ``S_Omega(Omega) = S(Omega / 2 pi) / (2 pi) * 1e-6``.
- China's high-speed ballastless track spectrum (TB/T 3352-2014), vertical profile: a piecewise
  power law ``S(f) = A_i / f^n_i`` in mm^2/(1/m), f in 1/m, defined for 0.005-0.5 1/m (2-200 m)
  with switch frequencies 0.0187, 0.0474, 0.1533 1/m. Its coefficients (``TBT3352_VERTICAL``)
  are the same in three independent public codes (a MATLAB ``PowerSpectrum_ChineseHighSpeed``
  and two Python modules); the four segments meet at the switch frequencies to within 0.4 %,
  which a mistyped coefficient would break. Converted to rad/m as the trunk-line fit.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from railfbg.sim.scenario import Irregularity

FloatArray = NDArray[np.float64]

FRA_AV_CM2: dict[int, float] = {1: 1.2107, 2: 1.0181, 3: 0.6816, 4: 0.5376, 5: 0.2095, 6: 0.0339}
FRA_OMEGA_C = 0.8245
ORE_A: dict[str, float] = {"low": 4.032e-7, "high": 1.080e-6}
ORE_OMEGA_C = 0.8246
ORE_OMEGA_R = 0.0206
# (A, B, C, D, E, F, G) per rail; S in mm^2/(1/m), f in 1/m.
CHINESE_TRUNK: dict[str, tuple[float, float, float, float, float, float, float]] = {
    "left": (0.1270, -2.1531, 1.5503, 4.9835, 1.3891, -0.0327, 0.0018),
    "right": (0.3326, -1.3757, 0.5497, 2.4907, 0.4057, 0.0858, -0.0014),
}
# (segment's lower switch frequency in 1/m, A in mm^2/(1/m) * (1/m)^n, n) per segment.
TBT3352_VERTICAL: tuple[tuple[float, float, float], ...] = (
    (0.0, 1.0544e-5, 3.3891),
    (0.0187, 3.5588e-3, 1.9271),
    (0.0474, 1.9784e-2, 1.3643),
    (0.1533, 3.9488e-4, 3.4516),
)


def psd(spec: Irregularity, omega: FloatArray) -> FloatArray:
    """One-sided vertical-profile PSD (m^2/(rad/m)) at ``omega`` (rad/m), unbounded band."""
    w2 = np.asarray(omega, dtype=float) ** 2
    with np.errstate(divide="ignore"):
        if spec.psd == "fra":
            av = FRA_AV_CM2[spec.track_class] * 1e-4  # cm^2 -> m^2
            return np.asarray(spec.scale * av * FRA_OMEGA_C**2 / (w2 * (w2 + FRA_OMEGA_C**2)))
        if spec.psd == "ore":
            a = ORE_A[spec.grade]
            return np.asarray(a * ORE_OMEGA_C**2 / ((w2 + ORE_OMEGA_R**2) * (w2 + ORE_OMEGA_C**2)))
        if spec.psd == "chinese":
            a, b, c, d, e, f_, g = CHINESE_TRUNK[spec.grade]
            f = np.asarray(omega, dtype=float) / (2 * np.pi)
            s_f = a * (f * f + b * f + c) / (f**4 + d * f**3 + e * f * f + f_ * f + g)
            # mm^2/(1/m) -> m^2/(rad/m): dOmega = 2 pi df.
            return np.asarray(s_f * 1e-6 / (2 * np.pi))
        if spec.psd == "tbt3352":
            f = np.asarray(omega, dtype=float) / (2 * np.pi)
            seg = np.searchsorted([lo for lo, _, _ in TBT3352_VERTICAL], f, side="right") - 1
            coef = np.array([c for _, c, _ in TBT3352_VERTICAL])[seg]
            power = np.array([e for _, _, e in TBT3352_VERTICAL])[seg]
            return np.asarray(coef / f**power * 1e-6 / (2 * np.pi))
    raise ValueError(f"irregularity.psd: unknown PSD {spec.psd!r}")


def generate(spec: Irregularity, length: float, step: float, seed: int) -> FloatArray:
    """A Gaussian profile (m, positive down) of ``length`` m sampled every ``step`` m.

    Band-limited to wavelengths in [min_wavelength, max_wavelength]; the same seed gives the same
    profile. The first sample is at x = 0.
    """
    n_out = int(np.ceil(length / step)) + 1
    n = 1 << int(np.ceil(np.log2(max(n_out, 2 * spec.max_wavelength / step, 16))))
    d_omega = 2 * np.pi / (n * step)
    k = np.arange(n // 2 + 1)
    omega = (k * d_omega).astype(np.float64)
    band = (omega >= 2 * np.pi / spec.max_wavelength) & (omega <= 2 * np.pi / spec.min_wavelength)
    band[0] = False
    band[-1] = False
    rng = np.random.default_rng(seed)
    # Every bin draws its normals (the stream fixes the profile of a seed); only the band's few
    # hundred of the ~10^5 bins are weighted, the rest stay zero.
    re = rng.standard_normal(k.size)
    im = rng.standard_normal(k.size)
    coef = np.zeros(k.size, dtype=np.complex128)
    # irfft sums Re(c e^{i omega x}) with weight 2/n for the interior bins.
    coef[band] = ((re[band] + 1j * im[band]) * np.sqrt(psd(spec, omega[band]) * d_omega)) * (n / 2)
    profile = np.fft.irfft(coef, n=n)
    return np.asarray(profile[:n_out])
