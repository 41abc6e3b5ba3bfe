# SORL's loss (Espinosa-Dice et al., arXiv 2505.22866), the default loss=sorl: its settings, names and reference
# defaults are declared once in torchrl_sorl/trainer/config_schema.py (SORLLossSettings, defaults from
# SORLLoss.__init__); an environment changes them in conf/ogbench/ and conf/loss_env/sorl/.
defaults:
  - /torchrl_sorl/loss_sorl@_here_
