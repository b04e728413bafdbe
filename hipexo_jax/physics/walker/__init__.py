"""The walker: a sagittal neuromusculoskeletal human whose gait comes from its muscles and reflexes
(`body`: skeleton; `contact`: the ground; `mtu`: the muscles; `reflex`: their control; `sim`: the
1 kHz step with the exoskeleton)."""
