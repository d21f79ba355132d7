# --perturbation: cannot read timestamp value
name: !!timestamp not-a-date
